#!/usr/bin/env python3
"""Samples/s of the training loader: lazy augmented view, materialized Zarr, in-memory numpy baseline.

All three go through the same DataLoader path (GraspDataset-style batches of 16, label maps with
LabelConfig()), each with 0, 1 and 2 workers, interleaved over repetitions in one run, in two
output layouts: "full" (float32 image, int64 cls, float32 weight: 1.2 MB a sample) and "compact"
(uint8 image and cls, weight left to mgmodel.loader.expand on the device: 0.2 MB). Besides
wall-clock samples/s it reports CPU ms per sample over the main process and its workers, which
other jobs on the machine disturb far less, and the 2-core ceiling that implies. It also times
the materialization N → 22·N and each stage alone (zarr read, augment, label_map, batch fill,
hand-over from a worker). ``--input rgb rgbd`` also times the loaders reading depth (kinds
``lazy-rgbd``, ``zarr-rgbd``: each item's depth augmented, filled and aligned, :mod:`mgmodel.loader.decode`)
in the same interleaved run, and prints rgbd's samples/s as a ratio of rgb's; its synthetic episodes
then carry a depth image with a structured-light sensor's holes.

Source: ``--source`` shards; else the real collection in /tmp/mg6370 when present; else 6,370
(or ``--n``) synthetic render-like episodes written to a temporary shard. cv2 runs one thread
per process (set before the first cv2 call, so forked workers inherit it).
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import shutil
import statistics
import sys
import tempfile
import time

import cv2

cv2.setNumThreads(1)

import numpy as np  # noqa: E402
import psutil  # noqa: E402
import torch  # noqa: E402
from torch.utils.data import DataLoader, IterableDataset  # noqa: E402

from mgdata.augment import augment  # noqa: E402
from mgdata.augment import AugmentedShard, AugmentedView, materialize, read_training  # noqa: E402
from mgdata.episode.labels import LabelConfig, label_map  # noqa: E402
from mgdata.episode.synthetic import synthetic_episode  # noqa: E402
from mgdata.episode.synthetic_depth import depth_of  # noqa: E402
from mgmodel.choices import INPUTS  # noqa: E402
from mgmodel.depth import height_image  # noqa: E402
from mgmodel.loader import GraspDataset, labeled_batch  # noqa: E402
from mgmodel.loader.decode import align  # noqa: E402
from mgdata.zarr import ZarrWriter, open_dataset  # noqa: E402

REAL = "/tmp/mg6370"
BATCH = 16
LAYOUTS = {"full": dict(image_dtype="float32", targets="full"), "compact": dict(image_dtype="uint8", targets="compact")}


class InMemory(IterableDataset):
    """The baseline: the same augmented samples already in numpy arrays; label_map and batching only."""

    def __init__(self, rgb, mask, grasp, label, image_dtype, targets):
        self.rgb, self.mask, self.grasp, self.label = rgb, mask, grasp, label
        self.image_dtype, self.targets = image_dtype, targets

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        order = np.random.default_rng(wid).permutation(len(self.label))[wid::nw]
        cfg, labs, metas = LabelConfig(), [], []
        while True:
            for i in order:
                u, v, a = self.grasp[i]
                labs.append(label_map(self.rgb[i], self.mask[i], u, v, a, int(self.label[i]), cfg))
                metas.append((int(i), 0, False, 0.0, a, int(self.label[i])))
                if len(labs) == BATCH:
                    yield labeled_batch(labs, metas, self.image_dtype, self.targets, shared=info is not None)
                    labs, metas = [], []


def _rusage() -> float:
    """CPU seconds of this process and of its finished children (the writer's worker processes)."""
    import resource

    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def _cpu(procs) -> float:
    total = 0.0
    for p in procs:
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


def measure(dataset, workers: int, items: int) -> tuple[float, float]:
    """(samples/s, CPU ms per sample) over ``items`` samples after the first batch (startup excluded)."""
    loader = DataLoader(dataset, batch_size=None, num_workers=workers, prefetch_factor=4 if workers else None)
    it = iter(loader)
    next(it)
    me = psutil.Process()
    procs = [me, *me.children(recursive=True)]
    c0, t0, n = _cpu(procs), time.perf_counter(), 0
    for batch in it:
        n += len(batch["label"])
        if n >= items:
            break
    wall, cpu = time.perf_counter() - t0, _cpu(procs) - c0
    del it
    return n / wall, 1e3 * cpu / n


def depth_cost(view: AugmentedView, reps: int = 3) -> float:
    """CPU ms per augmented sample of its depth: read, augment, fill (height_image), align."""
    from mgdata.augment import augment_depth

    table, shard = view.table, open_dataset(list(view.table.paths)).shards[0]
    b = min(shard.block_size, len(shard))
    times = []
    for _ in range(reps):
        t = time.process_time()
        depth = shard.block(0, b, ["depth"])["depth"]
        for i in range(b):
            flip, degrees = view.variants[i % len(view.variants)]
            align(height_image(augment_depth(depth[i], flip, degrees)), table.u[i], table.v[i], table.angle[i],
                  LabelConfig())
        times.append((time.process_time() - t) / b)
    return 1e3 * statistics.median(times)


def stage_costs(view: AugmentedView, aug_path: str, reps: int = 3) -> dict:
    """Each stage alone, in this process, CPU ms per augmented sample (median of ``reps``): CPU time,
    not wall time, so that other jobs' time slices do not count."""
    table = view.table
    ds = open_dataset(list(table.paths))
    out = {k: [] for k in ("zarr read (episode block, per source)", "zarr read per item (/22)", "augment",
                           "label_map", "batch fill full", "batch fill compact", "materialized read (block)")}
    b = min(ds.shards[0].block_size, len(ds.shards[0]))
    read_training(ds.shards[0], 0, b, table.label[:b])  # warm: store metadata, page cache
    for rep in range(reps):
        start = b * (rep % (len(ds.shards[0]) // b))
        t = time.process_time()
        rgb, mask = read_training(ds.shards[0], start, start + b, table.label[start:start + b])
        dt = (time.process_time() - t) / b
        out["zarr read (episode block, per source)"].append(dt)
        out["zarr read per item (/22)"].append(dt / len(view.variants))
        samples = [table.sample(start + i, rgb[i], mask[i]) for i in range(b)]
        t = time.process_time()
        augs = [augment(s, *view.variants[k % len(view.variants)]) for k, s in enumerate(samples * 4)]
        out["augment"].append((time.process_time() - t) / len(augs))
        t = time.process_time()
        labs = [label_map(a.rgb, a.mask, a.u, a.v, a.angle, a.label, LabelConfig()) for a in augs]
        out["label_map"].append((time.process_time() - t) / len(labs))
        metas = [(0, 0, False, 0.0, 0.0, 1)] * BATCH
        for layout, kw in LAYOUTS.items():
            t = time.process_time()
            for k in range(0, len(labs) - BATCH + 1, BATCH):
                labeled_batch(labs[k:k + BATCH], metas, **kw)
            out[f"batch fill {layout}"].append((time.process_time() - t) / (len(labs) // BATCH * BATCH))
        a = AugmentedShard(aug_path)
        ab, fields = a.block_size, ("image", "mask", "u", "v", "angle", "label")
        blocks = min(4, len(a) // ab)
        t = time.process_time()
        for k in range(blocks):
            a.block(k * ab, (k + 1) * ab, fields)
        out["materialized read (block)"].append((time.process_time() - t) / (blocks * ab))
    return {k: 1e3 * statistics.median(v) for k, v in out.items()}


class _Empty(IterableDataset):
    """Batches of the right size and layout, no work: what handing a batch to the main process costs."""

    def __init__(self, h, w, layout):
        self.h, self.w, self.layout = h, w, layout

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        lab = label_map(np.zeros((self.h, self.w, 3), np.uint8), np.zeros((self.h, self.w), bool), 5, 5, 0.0, 1)
        labs, metas = [lab] * BATCH, [(0, 0, False, 0.0, 0.0, 1)] * BATCH
        while True:
            yield labeled_batch(labs, metas, **LAYOUTS[self.layout], shared=info is not None)


def _source(args, root: str) -> tuple[list[str], str]:
    depth = any(inp != "rgb" for inp in args.input)
    if args.source:
        return args.source, "given"
    real = sorted(glob.glob(os.path.join(REAL, "shard-*.zarr")))
    if real and args.n is None and not depth:
        return real, f"real collection {REAL}"
    n = args.n or 6370
    path = os.path.join(root, "episodes.zarr")
    t = time.perf_counter()
    rng = np.random.default_rng(0)
    with ZarrWriter(path, image_size=(224, 224), attrs={"object_set": "synthetic"}, has_depth=depth) as w:
        for i in range(n):
            e = synthetic_episode(i, realistic=True)
            if depth:  # each view its own holed depth, the pre-grasp one and the post view's
                e = dataclasses.replace(e, depth=depth_of(e.pre_mask, rng, patches=6, patch=8),
                                        post_depth=depth_of(e.post_mask, rng, patches=6, patch=8))
            w.append(e)
    print(f"synthesized {n} render-like episodes in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    return [path], "synthetic (realistic=True" + (", with sensor-like depth)" if depth else ")")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, help="quick mode: synthesize this many episodes (default: the real set or 6,370)")
    ap.add_argument("--source", nargs="+", help="episode shards to use instead")
    ap.add_argument("--items", type=int, default=3000, help="samples timed per measurement (default 3000)")
    ap.add_argument("--reps", type=int, default=3, help="interleaved repetitions (default 3)")
    ap.add_argument("--baseline", type=int, default=2048, help="augmented samples held in memory for the baseline")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--kinds", nargs="+", default=["lazy", "zarr", "numpy"], choices=["lazy", "zarr", "numpy"])
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=list(LAYOUTS))
    ap.add_argument("--input", nargs="+", default=["rgb"], choices=INPUTS,
                    help="what the loaders read: rgb (default) and/or rgbd/depth, which read each item's depth "
                         "too (the lazy and zarr kinds; the numpy baseline stays rgb)")
    ap.add_argument("--write-workers", type=int, default=2, help="processes for the materialization (default 2)")
    ap.add_argument("--aug", help="reuse this materialized shard instead of writing one (skips the write timing)")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    root = tempfile.mkdtemp(prefix="mgbench-loader-", dir=os.environ.get("TMPDIR", "/tmp"))
    result = {"load_avg_start": os.getloadavg()}
    try:
        paths, origin = _source(args, root)
        view = AugmentedView(paths)
        result.update(source=origin, paths=paths, episodes=len(view.table), items=len(view),
                      untrainable=view.untrainable, skipped=len(view.skipped))
        if args.aug:
            aug = args.aug
        else:
            aug = os.path.join(root, "augmented.zarr")
            t, c = time.perf_counter(), _rusage()
            shard = materialize(paths, aug, workers=args.write_workers)
            wall, cpu = time.perf_counter() - t, _rusage() - c
            stored, raw = shard.nbytes()
            result["materialize"] = {"samples": len(shard), "seconds": wall, "samples_per_s": len(shard) / wall,
                                     "cpu_s": cpu, "cpu_ms_per_sample": 1e3 * cpu / len(shard),
                                     "workers": args.write_workers, "disk_MiB": stored / 2**20,
                                     "raw_MiB": raw / 2**20, "compression": raw / stored,
                                     "KiB_per_sample": stored / 1024 / len(shard),
                                     "load_avg": os.getloadavg()}
            print(json.dumps(result["materialize"]), file=sys.stderr)
        result["stages_ms"] = stage_costs(view, aug)
        if any(inp != "rgb" for inp in args.input):
            result["stages_ms"]["depth (read, augment, fill, align)"] = depth_cost(view)
        h, w = view.table.height, view.table.width
        result["handover"] = {layout: measure(_Empty(h, w, layout), 1, args.items)[0] for layout in LAYOUTS}
        m = min(args.baseline, len(view)) if "numpy" in args.kinds else 1
        picks = np.random.default_rng(0).choice(len(view), m, replace=False)
        samples = [view[int(j)] for j in picks]
        rgb, mask = np.stack([s.rgb for s in samples]), np.stack([s.mask for s in samples])
        grasp = np.array([(s.u, s.v, s.angle) for s in samples])
        label = np.array([s.label for s in samples])
        del samples
        make = {"lazy": lambda kw, d: GraspDataset(paths, augment="all", batch_size=BATCH, depth=d, **kw),
                "zarr": lambda kw, d: GraspDataset(aug, batch_size=BATCH, depth=d, **kw),
                "numpy": lambda kw, d: InMemory(rgb, mask, grasp, label, **kw)}
        datasets = {(kind if inp == "rgb" else f"{kind}-{inp}", layout): make[kind](LAYOUTS[layout], inp != "rgb")
                    for layout in args.layouts for inp in args.input for kind in args.kinds
                    if inp == "rgb" or kind != "numpy"}
        runs: dict = {}
        keys = [(name, layout, w) for (name, layout) in datasets for w in args.workers]
        for rep in range(args.reps):
            for key in keys[rep % len(keys):] + keys[:rep % len(keys)]:
                name, layout, w = key
                runs.setdefault(key, []).append(measure(datasets[(name, layout)], w, args.items))
                print(f"rep {rep} {name:5} {layout:7} workers={w}: {runs[key][-1][0]:6.0f} samples/s "
                      f"{runs[key][-1][1]:.3f} CPU ms/sample (load {os.getloadavg()[0]:.1f})", file=sys.stderr)
        result["load_avg_end"] = os.getloadavg()
        result["loader"] = {}
        for (n, lay, w), v in runs.items():
            cpu = statistics.median(r[1] for r in v)
            result["loader"][f"{n}/{lay}/w{w}"] = {"samples_per_s": statistics.median(r[0] for r in v),
                                                   "cpu_ms_per_sample": cpu, "ceiling": min(max(w, 1), 2) * 1e3 / cpu}
        result["depth_ratio"] = {}
        for key, v in result["loader"].items():
            kind, rest = key.split("/", 1)
            base, _, inp = kind.partition("-")
            if inp and f"{base}/{rest}" in result["loader"]:  # same layout and workers, same run
                result["depth_ratio"][f"{base}/{rest}"] = {
                    "input": inp, "ratio": v["samples_per_s"] / result["loader"][f"{base}/{rest}"]["samples_per_s"],
                    "cpu_ratio": v["cpu_ms_per_sample"] / result["loader"][f"{base}/{rest}"]["cpu_ms_per_sample"]}
    finally:
        shutil.rmtree(root, ignore_errors=True)
    _report(result)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


def _report(r: dict) -> None:
    print(f"source: {r['source']}: {r['episodes']} episodes → {r['items']} augmented items "
          f"({r['untrainable']} untrainable, {r['skipped']} variants skipped); load average "
          f"{r['load_avg_start'][0]:.1f} → {r['load_avg_end'][0]:.1f} (2 cores; other jobs share them)")
    if "materialize" in r:
        m = r["materialize"]
        print(f"materialize {r['episodes']} → {m['samples']}: {m['seconds']:.1f} s "
              f"({m['samples_per_s']:.0f} samples/s, {m['workers']} workers), {m['cpu_s']:.0f} CPU s "
              f"({m['cpu_ms_per_sample']:.2f} ms a sample: ≈ {m['cpu_s'] / 2:.0f} s on 2 idle cores), "
              f"{m['disk_MiB']:.0f} MiB on disk ({m['KiB_per_sample']:.1f} KiB a sample), "
              f"{m['compression']:.1f}× compression of {m['raw_MiB']:.0f} MiB")
    print("stage costs, one core, CPU ms per augmented sample:")
    for k, v in r["stages_ms"].items():
        print(f"  {k:<40} {v:7.3f}")
    for k, v in r["handover"].items():
        print(f"  hand-over from 1 worker, {k:<7} (no work, wall) {1e3 / v:7.3f}  ({v:.0f} samples/s)")
    print("ceiling: samples/s if this CPU cost had its cores to itself (1 core without workers, else 2)")
    print(f"{'loader':<8} {'layout':<8} {'workers':>7} {'samples/s':>10} {'CPU ms/sample':>14} {'ceiling':>8}")
    for k, v in r["loader"].items():
        name, layout, w = k.split("/")
        print(f"{name:<8} {layout:<8} {w[1:]:>7} {v['samples_per_s']:>10.0f} {v['cpu_ms_per_sample']:>14.3f} "
              f"{v['ceiling']:>8.0f}")
    for k, v in r.get("depth_ratio", {}).items():
        print(f"{v['input']} / rgb, {k}: {v['ratio']:.2f}× samples/s, {v['cpu_ratio']:.2f}× CPU per sample")


if __name__ == "__main__":
    main()
