"""Memory for a batch, checked before a run starts: a batch that cannot fit is refused, one that may not
fit is warned about (the CPU counts for ``workers`` and ``threads`` are checked in :mod:`.config`).

The estimate is what autograd keeps for the backward pass, per sample: the network runs once at
batch 1 and once at batch 2 on torch's ``meta`` device (shapes only, no memory, a fraction of a
second) with a hook that adds up the bytes of every tensor saved for backward. That is a lower
bound of a step's peak: measured on the CPU here, the peak grows by 1.5–2× those bytes per
sample (the gradients of the activations come on top), and a 16-bit autocast halves at most.
So a batch whose lower bound exceeds the memory there is cannot run and is refused; one whose
2× estimate exceeds the memory free now gets a warning. The meta run costs about a second the
first time in a process (torch sets up its meta kernels), so it is skipped where even
``MAX_BYTES_PER_PIXEL`` (above every preset's) fits twice over: every small run.
"""

from __future__ import annotations

import os
import sys

import torch

from mgdata.errors import DataError
from mgdata.machine import available_memory

from mgmodel.nets import ModelConfig

__all__ = ["MAX_BYTES_PER_PIXEL", "PEAK_FACTOR", "activation_bytes", "check_memory", "memory_limits"]

#: A step's peak per sample over the saved-activation bytes (measured 1.5–2.0 on the CPU; the warning's factor).
PEAK_FACTOR = 2.0
#: Saved bytes per input pixel and sample above every preset's (measured, fp32, any size: metagrasp
#: small 204, full 2,540; mag small 90, full 1,950).
MAX_BYTES_PER_PIXEL = 4096
_GIB = 2**30


def activation_bytes(model_config: ModelConfig, size: int) -> int | None:
    """Bytes saved for backward per sample of a ``size``² input, in training mode; None if the meta run fails."""

    def saved(batch: int) -> int:
        seen: dict[int, int] = {}  # storage → bytes: views of one storage count once

        def pack(t: torch.Tensor) -> torch.Tensor:
            storage = t.untyped_storage()
            seen[storage._cdata] = storage.nbytes()
            return t

        with torch.device("meta"):
            model = model_config.build().train()
            x = torch.empty(batch, 3, size, size)
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            model(x)
        return sum(seen.values())

    try:
        return max(0, saved(2) - saved(1))
    except Exception:  # an op without a meta kernel: no estimate, the run goes on unchecked
        return None


def memory_limits(device: torch.device) -> tuple[int | None, int | None]:
    """(total, available now) bytes where a batch lives: the GPU's, or this machine's RAM (and its cgroup limit)."""
    if device.type == "cuda":
        free, total = torch.cuda.mem_get_info(device)
        return total, free
    total = available = None
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        pass
    available = available_memory()
    for name in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(name) as f:
                text = f.read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < (total or 2**62):
            total = int(text)
            available = min(available or total, total)
        break
    return total, available


def check_memory(model_config: ModelConfig, size: int, batch: int, device: torch.device,
                 amp: torch.dtype | None, world: int = 1) -> int | None:
    """Refuse a ``batch`` that cannot fit, warn about one that may not; returns the per-sample estimate.

    ``batch`` is the global batch: on CUDA each of the ``world`` ranks holds its share on its own
    GPU, on the CPU all ranks share this machine's memory.
    """
    samples = batch // world if device.type == "cuda" else batch
    total, available = memory_limits(device)
    if available is not None and PEAK_FACTOR * MAX_BYTES_PER_PIXEL * size * size * samples <= available:
        return None  # far from any limit
    per_sample = activation_bytes(model_config, size)
    if not per_sample:
        return per_sample
    if amp in (torch.float16, torch.bfloat16):
        per_sample //= 2
    need = per_sample * samples
    where = "the GPU" if device.type == "cuda" else "this machine"
    what = (f"--batch {batch} at {size}x{size} ({model_config.arch}, preset {model_config.preset}) keeps at least "
            f"{need / _GIB:.1f} GiB for the backward pass ({per_sample / 2**20:.1f} MiB a sample"
            f"{' per rank' if samples != batch else ''})")
    if total is not None and need > total:
        most = max(1, total // per_sample)
        raise DataError(f"batch: {what}, more than the {total / _GIB:.1f} GiB of {where}; "
                        f"use --batch {min(most, batch - 1) * (world if device.type == 'cuda' else 1)} or less")
    if available is not None and PEAK_FACTOR * need > available:
        print(f"metagrasp train: warning: {what}, about {PEAK_FACTOR * need / _GIB:.1f} GiB at its peak, and "
              f"{available / _GIB:.1f} GiB of {where} are free: it may swap or run out of memory; a smaller "
              f"--batch is safer", file=sys.stderr)
    return per_sample
