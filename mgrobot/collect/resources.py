"""What a collection asks of the machine, checked before any worker starts.

Every worker is a process with its own SAPIEN scene; measured here (2 CPUs, lavapipe, peak RSS of
the worker process over a whole run): 335 MiB at 96², 354 MiB at 224², 716 MiB at 1024², i.e.
≈ 332 MiB + 384 bytes per image pixel (the estimate takes 340 MiB, above all three); the parent
adds ≈ 180 MiB. An on-policy worker (``--policy network``) also holds torch and the network:
measured 710–755 MiB at 224² with the small preset, so it counts :data:`NETWORK_BYTES` more.
A collection's disk use (Zarr shard + MCAP part, as ``du`` counts it; 32 CGS episodes of the train
set, 1 worker, 16 at 448²) depends first on the scene: randomized scenes (any profile but ``none``)
carry pixel noise and textures, so their images barely compress — 103 kB per episode at 96²,
414–463 kB at 224² (two seeds; 414 kB with piles of up to 5), 1,692 kB at 448², ≈ 26 kB +
8.3 bytes per pixel (the shard's two rgb images alone are 6 bytes per pixel raw, and lz4 barely
shrinks them) — while the paper's grey scenes took 25 kB at 224² (28 kB with piles of up to 5;
earlier, 66.6 kB of files at 1024²). The estimate takes ≈ 1.25× the randomized fit and ≈ 1.5×
the grey one: 559 kB and 40 kB per episode at 224². Piles stayed inside both margins, so they get
no term of their own. Those were images as rendered (``--sensor ideal``). Behind the realistic
sensor (the default) the colour noise leaves no scene compressible and the sensor's float32 depth
of both views is recorded too (the pre-grasp one and the post view's, a duplicate of it where
there was no corrected view): 145 kB per episode at 96² and 626 kB at 224² randomized, 129 and
567 kB grey (32 episodes at 224², 16 at 96², 38–53 % positive), ≈ 37 kB + 11.7 bytes per pixel
(before the post view's depth: 133 and 564 kB randomized). A positive costs ≈ 28 kB at 224² more
than a negative (its post depth in the log does not repeat the pre one), so an all-positive
collection would take ≈ 640 kB; the estimate takes ≈ 1.25× the fit whatever the scene, 784 kB at
224².

Bounds: at most :data:`WORKERS_PER_CPU` workers per CPU this process may use (more only queue for
the same cores) and no more than the available memory holds at the estimate above: more is an
error naming the largest count that fits, not a silently smaller pool, since the worker count
decides how the ids are split into shards. On ``--resume`` the count is the collection's own, so
more than the CPUs is only a warning there; more than the memory holds stays an error. A
collection whose estimated size exceeds the free disk space is refused; one that would fill
more than half of it gets a warning.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from mgdata.machine import available_memory, cpu_count

from mgrobot.collect.config import CollectConfig
from mgrobot.errors import FieldError
from mgrobot.sim.constants import WORKERS_PER_CPU
from mgrobot.sim.randomize import parse_randomize

__all__ = ["NETWORK_BYTES", "PARENT_BYTES", "WORKERS_PER_CPU", "available_memory", "check_resources", "cpu_count",
           "episode_bytes", "worker_bytes"]

PARENT_BYTES = 200 * 2**20
_MiB = 2**20
NETWORK_BYTES = 450 * _MiB


def worker_bytes(image_size: int, policy: str = "random") -> int:
    """Estimated peak resident memory of one worker process at ``image_size``² images (measured, see above)."""
    return 340 * _MiB + 384 * image_size * image_size + (NETWORK_BYTES if policy == "network" else 0)


def episode_bytes(image_size: int, randomized: bool = True, sensor: str = "realistic") -> int:
    """Estimated disk bytes of one episode (shard + log) at ``image_size``² images, above the measured
    sizes (see above); ``randomized``: any scene randomization but ``none``; ``sensor``: the collection's."""
    pixels = image_size * image_size
    if sensor != "ideal":
        return int(46_000 + 14.7 * pixels)
    return int(32_000 + 10.5 * pixels) if randomized else int(36_000 + 0.08 * pixels)


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return ""


def _used_bytes(folder: Path) -> int:
    total = 0
    for root, _, files in os.walk(folder):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except OSError:
                pass
    return total


def _free_bytes(folder: Path) -> int | None:
    """Free space on the file system ``folder`` is (or will be) on: that of its nearest existing ancestor."""
    path = folder.resolve()
    while not path.exists() and path != path.parent:
        path = path.parent
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return None


def check_resources(config: CollectConfig, resume: bool = False) -> list[str]:
    """Refuse (:class:`FieldError` on ``workers`` or ``samples``) what this machine cannot hold; returns warnings."""
    notes = []
    cpus, per_worker = cpu_count(), worker_bytes(config.image_size, config.policy)
    cpu_bound = WORKERS_PER_CPU * cpus
    if config.workers > cpu_bound:
        why = f"{config.workers} is more than {WORKERS_PER_CPU} per CPU ({cpus} CPUs here: at most {cpu_bound})"
        if not resume:
            raise FieldError("workers", f"{why}; more only wait for the same cores")
        notes.append(f"--workers: the collection's {why}; it will run, slowly")
    memory = available_memory()
    if memory is not None:
        fits = max(0, (memory - PARENT_BYTES) // per_worker)
        if config.workers > fits:
            raise FieldError("workers", f"{config.workers} workers need ≈ {_size(config.workers * per_worker)} "
                                        f"(≈ {_size(per_worker)} each at {config.image_size}² images) but "
                                        f"{_size(memory)} is available: at most {fits} fit"
                                        + ("; resume on a machine with more memory" if resume else ""))
    out = Path(config.out)
    randomized = parse_randomize(config.randomize) is not None
    each = episode_bytes(config.image_size, randomized, config.sensor)
    need = config.samples * each
    if resume and out.is_dir():
        need = max(0, need - _used_bytes(out))
    free = _free_bytes(out)
    if free is not None:
        if need > free:
            raise FieldError("samples", f"{config.samples} episodes at {config.image_size}² need ≈ {_size(need)} "
                                        f"more on disk, {_size(free)} is free where {out} is (≈ {_size(each)} "
                                        f"per episode, {'randomized' if randomized else 'grey'} scenes, "
                                        f"{config.sensor} sensor); "
                                        "collect fewer, or into a folder on a larger disk")
        if need > free / 2:
            notes.append(f"--samples: the collection will take ≈ {_size(need)} of the {_size(free)} free "
                            f"where {out} is")
    return notes
