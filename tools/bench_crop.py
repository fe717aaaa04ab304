"""Training throughput on windows around the grasp (``train --crop``) against whole images.

Real training runs (`metagrasp train`'s own loop, its loader included) on a collection, the crop
sizes interleaved repetition by repetition so the machine's drift hits them alike; each run's
rate is the median ``samples_per_s`` of its steps after a warm-up, and the table gives each
size's median rate and its ratio to whole images.

    .venv/bin/python tools/bench_crop.py --data data/ --crops 0 128 96 --steps 60 --reps 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mgmodel.trainer import TrainConfig, train  # noqa: E402


def run_rate(data: list[str], crop: int, steps: int, threads: int, out: Path) -> float:
    cfg = TrainConfig(out=str(out), data=tuple(data), steps=steps, crop=crop, threads=threads, augment="random",
                      momentum=0.9, lr=0.01, clip=False, val_fraction=0.02, predict_episodes=0, save_every=10**6,
                      checkpoint_minutes=0, eval_every=10**6, progress=False)
    train(cfg)
    rates = [r["samples_per_s"] for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())
             if r["kind"] == "train" and r["step"] > steps // 4]
    return statistics.median(rates)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="episode shards or a collection folder")
    p.add_argument("--crops", nargs="+", type=int, default=[0, 128, 96], help="window sides (0: whole images)")
    p.add_argument("--steps", type=int, default=60, help="steps per run (default 60; the first quarter is warm-up)")
    p.add_argument("--reps", type=int, default=2, help="runs per crop size, interleaved (default 2)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = p.parse_args(argv)
    rates: dict[int, list[float]] = {c: [] for c in args.crops}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.reps):
            for crop in args.crops:
                rates[crop].append(run_rate(args.data, crop, args.steps, args.threads, Path(tmp) / f"{crop}-{rep}"))
                print(f"rep {rep + 1}/{args.reps}, crop {crop or 'whole'}: {rates[crop][-1]:.1f} samples/s",
                      file=sys.stderr)
    base = statistics.median(rates[args.crops[0]])
    first = args.crops[0] or "whole"
    print(f"| crop | train samples/s (median of {args.reps}, batch 8, {args.threads} thread(s)) | vs {first} |")
    print("|---|---|---|")
    for crop in args.crops:
        r = statistics.median(rates[crop])
        print(f"| {f'{crop}²' if crop else 'whole image'} | {r:.1f} | {r / base:.2f}× |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
