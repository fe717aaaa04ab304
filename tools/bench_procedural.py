"""Collection cost of the generated set against the embedded train set, measured in the same run.

Every trial of ``--objects procedural`` draws one of 2,000 objects, so nearly every trial builds a
model and its SAPIEN body; ``train`` (35 objects) builds each once. Whole collections of each are
alternated round by round (train, procedural, procedural, train, ...), and each is timed by the CPU
its worker processes used (``RUSAGE_CHILDREN``), which a busy shared machine does not inflate the
way it inflates wall time; wall trials/s are printed beside it.

    .venv/bin/python tools/bench_procedural.py                  # 2 rounds of 300 samples, 1 worker
    .venv/bin/python tools/bench_procedural.py --samples 600 --rounds 3 --workers 2
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(objects: str, args, seed: int, root: Path) -> dict:
    from mgrobot.collect import CollectConfig, collect

    out = root / f"{objects.replace(':', '_')}-{seed}"
    cpu, wall = _children_cpu(), time.perf_counter()
    summary = collect(CollectConfig(objects=objects, samples=args.samples, workers=args.workers, seed=seed,
                                    image_size=args.image_size, out=str(out)), show_progress=False)
    cpu, wall = _children_cpu() - cpu, time.perf_counter() - wall
    trials = summary.total("trials")
    shutil.rmtree(out)
    return {"objects": objects, "seed": seed, "trials": trials, "cpu_s": cpu, "wall_s": wall}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="CPU per trial of collecting from the procedural set against train")
    ap.add_argument("--samples", type=int, default=300, help="episodes per collection (default 300)")
    ap.add_argument("--rounds", type=int, default=2, help="train/procedural pairs (default 2)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--procedural", default="procedural", help="the generated set's spec (default procedural)")
    args = ap.parse_args(argv)
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench_procedural_") as tmp:
        for r in range(args.rounds):
            order = ("train", args.procedural) if r % 2 == 0 else (args.procedural, "train")
            for objects in order:
                runs.append(_run(objects, args, r, Path(tmp)))
                row = runs[-1]
                print(f"round {r} {objects:<12} {row['trials']:>5} trials  {row['cpu_s'] / row['trials'] * 1e3:6.1f} "
                      f"CPU ms/trial  {row['trials'] / row['wall_s']:5.1f} trials/s wall  "
                      f"(load {os.getloadavg()[0]:.1f})", flush=True)
    total = {name: [sum(r[k] for r in runs if r["objects"] == name) for k in ("trials", "cpu_s", "wall_s")]
             for name in ("train", args.procedural)}
    per = {name: cpu / trials * 1e3 for name, (trials, cpu, _) in total.items()}
    ratio = per[args.procedural] / per["train"]
    print(json.dumps({"cpu_ms_per_trial": {k: round(v, 1) for k, v in per.items()},
                      "procedural_over_train": round(ratio, 3),
                      "trials_per_s_wall": {k: round(t / w, 2) for k, (t, _, w) in total.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
