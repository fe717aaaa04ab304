"""Memory for a batch, checked before a run starts: a batch that cannot fit is refused, one that may not
fit is warned about (the CPU counts for ``workers`` and ``threads`` are checked in :mod:`.config`);
and memory for one inference (:func:`check_inference_memory`, ``metagrasp predict``), the same way.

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

import copy
import math
import os
import sys
import weakref

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from mgdata.errors import DataError
from mgdata.machine import available_memory
from mgdata.episode.records import N_ANGLES

from mgmodel.nets import ModelConfig

__all__ = ["MAX_BYTES_PER_PIXEL", "MAX_INFERENCE_BYTES_PER_PIXEL", "PEAK_FACTOR", "activation_bytes",
           "check_inference_memory", "check_memory", "inference_bytes", "memory_limits"]

#: A step's peak per sample over the saved-activation bytes (measured 1.5–2.0 on the CPU; the warning's factor).
PEAK_FACTOR = 2.0
#: Saved bytes per input pixel and sample above every preset's (measured, fp32, any size: metagrasp
#: small 204, full 2,540; mag small 90, full 1,950).
MAX_BYTES_PER_PIXEL = 4096
#: Bytes per image pixel that a 16-orientation inference holds at its peak, above every preset's
#: (:func:`inference_bytes`: metagrasp small 2,112, full 5,952; mag small 1,536, full 4,608).
MAX_INFERENCE_BYTES_PER_PIXEL = 8192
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
            x = torch.empty(batch, model_config.channels, size, size)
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


class _LiveBytes(TorchDispatchMode):
    """The bytes of the tensors alive at once, op by op: each new storage counts until its tensor is collected."""

    def __init__(self):
        super().__init__()
        self.live = self.peak = 0
        self.seen: set[int] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor) and t.untyped_storage()._cdata not in self.seen:
                key, n = t.untyped_storage()._cdata, t.untyped_storage().nbytes()
                self.seen.add(key)
                self.live += n
                self.peak = max(self.peak, self.live)
                weakref.finalize(t, self._free, key, n)
        return out

    def _free(self, key: int, n: int) -> None:
        self.seen.discard(key)
        self.live -= n


def inference_bytes(model: torch.nn.Module, height: int, width: int, n_angles: int = N_ANGLES,
                    tta: str = "none") -> int | None:
    """Peak bytes of :func:`mgmodel.infer.predict` on a ``height``×``width`` image; None if the meta run fails.

    The network's forward of the n rotated images is run on torch's ``meta`` device (shapes only: an
    8000² image costs nothing) with the live tensors added up op by op; predict's own n-image tensors
    come on top: the rotated input, the two sampling grids, the maps turned back and their NumPy copy
    (and with ``tta="flip"`` the flipped input and its maps). Measured on the CPU here for the shipped
    network, the process's peak grows by 1,850–2,090 bytes a pixel (1,024² and 512²); this says 2,304."""
    pixels = height * width
    extra = n_angles * pixels * (4 * 3 + 2 * 4 * 2 + 4 * 3 + 4 * 3)
    if tta == "flip":
        extra += n_angles * pixels * (4 * 3 + 4 * 3)
    try:
        meta = copy.deepcopy(model).to("meta").eval()
        with torch.device("meta"):
            x = torch.empty(n_angles, getattr(getattr(model, "config", None), "channels", 3), height, width)
        mode = _LiveBytes()
        with torch.inference_mode(), mode:
            torch.softmax(meta(x).float(), dim=1)
    except Exception:  # an op without a meta kernel: no estimate, the inference goes on unchecked
        return None
    return mode.peak + extra


def check_inference_memory(model: torch.nn.Module, height: int, width: int, device: torch.device,
                           n_angles: int = N_ANGLES, tta: str = "none", fix: str = "use a smaller image") -> None:
    """Refuse an image whose inference cannot fit in the memory free now, naming the largest square that does.

    Skipped, without the meta run, where even :data:`MAX_INFERENCE_BYTES_PER_PIXEL` fits (every image of a
    trained size)."""
    _, available = memory_limits(device)
    pixels = height * width
    if available is None or MAX_INFERENCE_BYTES_PER_PIXEL * (2 if tta == "flip" else 1) * pixels <= available:
        return
    need = inference_bytes(model, height, width, n_angles, tta)
    if not need or need <= available:
        return
    side = math.isqrt(int(available * pixels / need))
    where = "the GPU" if device.type == "cuda" else "this machine"
    raise DataError(f"a {width}x{height} image needs about {need / _GIB:.1f} GiB for the {n_angles} orientations "
                    f"({need / pixels:.0f} bytes a pixel), more than the {available / _GIB:.1f} GiB free on {where}; "
                    f"images up to about {side}x{side} fit: {fix}")
