"""Processes and devices: this process's place in a torchrun job, joining and leaving its process
group, what crosses the ranks, the device and the mixed-precision dtype.

Under ``torchrun`` (WORLD_SIZE > 1) the group uses gloo on the CPU (how it is tested) and NCCL
on CUDA; a world of 1 is a plain single-process run that never touches ``torch.distributed``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from mgdata.errors import DataError

__all__ = ["DistEnv", "agree", "amp_dtype", "average", "gather", "pick_device", "process_group", "seeded_generator"]


@dataclass(frozen=True)
class DistEnv:
    """This process's place in a torchrun job (world 1: a plain single-process run)."""

    world: int = 1
    rank: int = 0
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> "DistEnv":
        try:
            world = int(os.environ.get("WORLD_SIZE", "1"))
            rank = int(os.environ.get("RANK", "0"))
            local = int(os.environ.get("LOCAL_RANK", str(rank)))
        except ValueError:
            raise DataError("WORLD_SIZE, RANK and LOCAL_RANK must be integers (as torchrun sets them)") from None
        if world < 1 or not 0 <= rank < world:
            raise DataError(f"RANK {rank} is outside a WORLD_SIZE of {world}")
        return cls(world, rank, local)

    @property
    def main(self) -> bool:
        return self.rank == 0


@contextmanager
def process_group(env: DistEnv, device: str) -> Iterator[None]:
    """Join the job's process group for the block (gloo on the CPU, NCCL on CUDA) and leave it after;
    nothing for a world of 1 or a group joined already (by the caller, who then leaves it)."""
    joined = False
    if env.world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device != "cpu" and torch.cuda.is_available() else "gloo")
        joined = True
    try:
        yield
    finally:
        if joined:
            dist.destroy_process_group()


def average(value: torch.Tensor, env: DistEnv) -> torch.Tensor:
    """The mean of ``value`` over the ranks (in place; ``value`` itself in a world of 1)."""
    if env.world > 1:
        dist.all_reduce(value)
        value /= env.world
    return value


def agree(flag: bool, env: DistEnv, device: torch.device) -> bool:
    """Whether any rank's ``flag`` is set, the same answer on every rank (a collective step: all call it)."""
    if env.world == 1:
        return flag
    value = torch.tensor([int(flag)], device=device)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item())


def gather(obj, env: DistEnv) -> list:
    """Every rank's ``obj``, in rank order (``[obj]`` in a world of 1)."""
    if env.world == 1:
        return [obj]
    out = [None] * env.world
    dist.all_gather_object(out, obj)
    return out


def seeded_generator(*key: int) -> torch.Generator:
    """A torch generator of its own for a data loader (key: seed, epoch, rank…), so that neither loading
    nor evaluation draws from the global RNG that a resumed run restores."""
    g = torch.Generator()
    g.manual_seed(int(np.random.SeedSequence(list(key)).generate_state(1, np.uint64)[0] >> 1))
    return g


def pick_device(name: str, env: DistEnv) -> torch.device:
    """auto: CUDA when present (rank's local GPU under torchrun), else the CPU."""
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise DataError("device: cuda asked for, but torch sees no CUDA device; use --device cpu or auto")
        torch.cuda.set_device(env.local_rank % torch.cuda.device_count())
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def amp_dtype(mode: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype: auto = bf16 where the GPU has it, else fp16; none on the CPU."""
    if mode == "off" or device.type != "cuda":
        if mode in ("bf16", "fp16") and device.type != "cuda":
            raise DataError(f"amp: {mode} needs CUDA here; use --amp auto or off on the CPU")
        return None
    if mode == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.bfloat16 if mode == "bf16" else torch.float16
