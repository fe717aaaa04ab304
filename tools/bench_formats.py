#!/usr/bin/env python3
"""Write and read N synthetic 224² episodes through MCAP and Zarr beside a raw numpy baseline.

Every format is measured in the same run, interleaved over repetitions, and the median is
reported with its ratio to numpy.save/load of the same arrays: this machine drifts up to 2×,
so only same-run ratios are comparable. Pinned to one core with ``taskset -c 0`` when available.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time

import numpy as np

from mgdata.mcap import McapWriter, read_mcap
from mgdata.episode.records import IMAGE_FIELDS
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrShard, ZarrWriter


def _size(path: str) -> int:
    if os.path.isfile(path):
        return os.path.getsize(path)
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def bench_numpy(eps, root):
    path = os.path.join(root, "np")
    os.makedirs(path)
    t0 = time.perf_counter()
    for ep in eps:
        for name in IMAGE_FIELDS:
            np.save(os.path.join(path, f"{ep.episode_id}-{name}.npy"), getattr(ep, name))
    t1 = time.perf_counter()
    for ep in eps:
        for name in IMAGE_FIELDS:
            np.load(os.path.join(path, f"{ep.episode_id}-{name}.npy"))
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, _size(path)


def bench_mcap(eps, root):
    path = os.path.join(root, "e.mcap")
    t0 = time.perf_counter()
    with McapWriter(path) as w:
        for ep in eps:
            w.write(ep)
    t1 = time.perf_counter()
    n = sum(1 for _ in read_mcap(path))
    t2 = time.perf_counter()
    assert n == len(eps)
    return t1 - t0, t2 - t1, _size(path)


def _write_zarr(eps, root) -> tuple[str, float]:
    """The episodes as one shard; returns its path and the seconds writing took."""
    path = os.path.join(root, "e.zarr")
    first = eps[0]
    t0 = time.perf_counter()
    with ZarrWriter(path, image_size=(first.camera.height, first.camera.width)) as w:
        for ep in eps:
            w.append(ep)
    return path, time.perf_counter() - t0


def bench_zarr(eps, root):
    path, write_s = _write_zarr(eps, root)
    t1 = time.perf_counter()
    shard = ZarrShard(path)
    fields = [f for f in shard.fields if f != "meta"]  # what a training loader reads: images + columns
    n = 0
    for start in range(0, len(shard), shard.block_size):
        block = shard.block(start, min(start + shard.block_size, len(shard)), fields=fields)
        n += len(block["pre_rgb"])
    t2 = time.perf_counter()
    assert n == len(eps)
    return write_s, t2 - t1, _size(path)


def bench_zarr_episodes(eps, root):
    """Zarr read back as whole validated Episode objects (images + JSON metadata)."""
    path, write_s = _write_zarr(eps, root)
    t1 = time.perf_counter()
    n = sum(1 for _ in ZarrShard(path).iter_episodes())
    t2 = time.perf_counter()
    assert n == len(eps)
    return write_s, t2 - t1, _size(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", "--episodes", type=int, default=256, help="episodes per repetition (default 256)")
    ap.add_argument("-r", "--repeats", type=int, default=3, help="interleaved repetitions (default 3)")
    ap.add_argument("--size", type=int, default=224, help="image side in pixels (default 224)")
    ap.add_argument("--noisy", action="store_true", help="synthetic images with pixel noise (compress worse)")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one core")
    args = ap.parse_args()
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    eps = [synthetic_episode(i, size=args.size, realistic=not args.noisy) for i in range(args.episodes)]
    mb = sum(getattr(e, f).nbytes for e in eps for f in IMAGE_FIELDS) / 1e6
    benches = {"numpy save/load": bench_numpy, "mcap": bench_mcap, "zarr (blocks)": bench_zarr,
               "zarr (episodes)": bench_zarr_episodes}
    times = {k: ([], [], 0) for k in benches}
    for _ in range(args.repeats):
        for name, fn in benches.items():
            root = tempfile.mkdtemp(prefix="mgbench-")
            try:
                w, r, size = fn(eps, root)
            finally:
                shutil.rmtree(root, ignore_errors=True)
            times[name][0].append(w)
            times[name][1].append(r)
            times[name] = (times[name][0], times[name][1], size)
    n = args.episodes
    base_w = statistics.median(times["numpy save/load"][0])
    base_r = statistics.median(times["numpy save/load"][1])
    print(f"{n} episodes of {args.size}², 4 images each ({mb:.1f} MB raw), median of {args.repeats} interleaved runs, "
          "one core")
    print(f"{'format':<16} {'write ep/s':>10} {'write MB/s':>10} {'vs numpy':>8} {'read ep/s':>10} {'read MB/s':>10} "
          f"{'vs numpy':>8} {'disk MB':>8}")
    for name, (ws, rs, size) in times.items():
        w, r = statistics.median(ws), statistics.median(rs)
        print(f"{name:<16} {n / w:>10.0f} {mb / w:>10.0f} {base_w / w:>7.2f}× {n / r:>10.0f} {mb / r:>10.0f} "
              f"{base_r / r:>7.2f}× {size / 1e6:>8.1f}")
    both = statistics.median([a + b for a, b in zip(times["mcap"][0], times["zarr (blocks)"][0])])
    print(f"mcap + zarr write together: {n / both:.0f} episodes/s ({1e3 * both / n:.2f} ms per episode)")


if __name__ == "__main__":
    main()
