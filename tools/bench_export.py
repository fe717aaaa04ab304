#!/usr/bin/env python3
"""``metagrasp export lerobot`` speed and size against a Zarr copy of the same episodes, in the same run.

The baseline is the project's own Zarr writer (what ``convert`` does) on the same episodes, read
from the same source: both pay the source read, so the ratio is the cost of the LeRobot format
(PNG encoding, parquet, the stats). Sizes are the LeRobot folder against the source shard on
disk. Interleaved over repetitions, medians reported: this machine drifts up to 2×.

    python tools/bench_export.py -n 200                 # synthetic render-like 224² episodes
    python tools/bench_export.py --src data/collection  # a real collection folder
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time

from mgdata.datasets.dataset import expand_inputs
from mgdata.export import export_lerobot, read_lerobot
from mgdata.formats import iter_episodes, write_episodes
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrWriter


def _size(path: str) -> int:
    if os.path.isfile(path):
        return os.path.getsize(path)
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-n", type=int, default=200, help="synthetic episodes (default 200)")
    ap.add_argument("--size", type=int, default=224, help="synthetic image size (default 224)")
    ap.add_argument("--src", nargs="+", help="collection folders / shards to export instead of synthetic data")
    ap.add_argument("-r", "--repeat", type=int, default=3, help="repetitions (default 3)")
    args = ap.parse_args()
    root = tempfile.mkdtemp(prefix="bench-export-")
    try:
        if args.src:
            sources = expand_inputs(args.src, kind="zarr")
        else:
            shard = os.path.join(root, "src.zarr")
            with ZarrWriter(shard, image_size=(args.size, args.size)) as w:
                for i in range(args.n):
                    w.append(synthetic_episode(i, size=args.size, realistic=True))
            sources = [shard]
        n = sum(1 for _ in iter_episodes(sources))
        src_bytes = sum(_size(s) for s in sources)
        runs: dict[str, list[float]] = {"zarr": [], "lerobot png 1": [], "lerobot png 6": [], "read back": []}
        sizes: dict[str, int] = {}
        for r in range(args.repeat):
            out = os.path.join(root, f"zarr-{r}")
            t = time.perf_counter()
            write_episodes(out, iter_episodes(sources), "zarr")
            runs["zarr"].append(time.perf_counter() - t)
            sizes["zarr"] = _size(out)
            for level in (1, 6):
                out = os.path.join(root, f"lerobot-{level}-{r}")
                t = time.perf_counter()
                export_lerobot(iter_episodes(sources), out, png_level=level)
                runs[f"lerobot png {level}"].append(time.perf_counter() - t)
                sizes[f"lerobot png {level}"] = _size(out)
            t = time.perf_counter()
            assert sum(1 for _ in read_lerobot(os.path.join(root, f"lerobot-1-{r}"))) == n
            runs["read back"].append(time.perf_counter() - t)
        base = statistics.median(runs["zarr"])
        print(f"{n} episodes from {len(sources)} shard(s), {src_bytes / 2**20:.1f} MiB on disk "
              f"({src_bytes / n / 1024:.1f} KiB/episode); median of {args.repeat}")
        print(f"{'':16} {'ep/s':>8} {'vs zarr':>8} {'MiB':>8} {'KiB/ep':>8} {'size vs source':>15}")
        for name, secs in runs.items():
            med = statistics.median(secs)
            size = sizes.get(name if name != "read back" else "lerobot png 1")
            ratio = "" if name == "read back" else f"{base / med:7.2f}×"  # a read is no writer's rival
            print(f"{name:16} {n / med:8.1f} {ratio:>8} {size / 2**20:8.1f} {size / n / 1024:8.1f} "
                  f"{size / src_bytes:14.2f}×")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
