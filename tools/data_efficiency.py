"""The data-efficiency curve: grasp success against training-set size at one fixed training budget.

For each ``SIZE=COLLECTION`` it trains the same network with the same options and the same number
of steps (``metagrasp train``, ``--parallel`` runs side by side, one thread each), once per
``--train-seeds`` seed (one training says much about its seed), then evaluates each run's
``best.pt`` with ``metagrasp evaluate`` on the same object sets and seed, and the antipodal
baseline once beside them. Writes OUT/curve.png (success with 95 % Wilson intervals against size,
log scale, the baseline as a band; several seeds pooled, each one a hollow dot), OUT/curve.md
(the table) and OUT/curve.json; under another ``--rule`` than the paper's argmax, OUT/curve-RULE.*
from OUT/eval-SIZE-RULE. A run or an evaluation already complete in OUT is reused, so a stopped
curve continues, a second rule evaluates the same trainings, and a second seed adds to the first.

    python tools/data_efficiency.py --data 1000=data/p1k 3000=data/p3k 6370=data/p6k 20000=data/p20k \\
        --steps 10000 --crop 128 --objects household ../shared/objects/kit --grasps 3 --out curve
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from metagrasp.recipe import CROP, train_settings  # noqa: E402
from mgdata.files.atomic import write_json, write_text  # noqa: E402
from mgdata.cliargs import at_least  # noqa: E402
from mgdata.files.atomic import write_png  # noqa: E402
from mgmodel.choices import TTA  # noqa: E402
from mgrobot.policy import RULES  # noqa: E402
from mgrobot.evaluation.stats import Rate  # noqa: E402

ONE_THREAD = {**os.environ, "OMP_NUM_THREADS": "1", "METAGRASP_PROGRESS_SECONDS": "120"}


def _metagrasp(args: list[str], log: Path) -> None:
    with log.open("a") as f:
        rc = subprocess.call([sys.executable, "-m", "metagrasp.cli", *args], stdout=f, stderr=subprocess.STDOUT,
                             env=ONE_THREAD)
    if rc:
        raise SystemExit(f"data_efficiency: `metagrasp {' '.join(args)}` failed ({rc}); see {log}")


def tag(size: int, seed: int) -> str:
    """A training's name in OUT: seed 0 keeps the bare size, so curves of one seed keep their folders."""
    return f"{size}" if seed == 0 else f"{size}-seed{seed}"


def train(size: int, seed: int, data: str, out: Path, args) -> Path:
    run = out / f"run-{tag(size, seed)}"
    log = run / "metrics.jsonl"
    if (run / "best.pt").is_file() and json.loads(log.read_text().splitlines()[-1])["step"] >= args.steps:
        return run
    resume = ["--resume"] if (run / "last.pt").is_file() else []
    _metagrasp(["train", "--data", data, "--out", str(run), "--steps", str(args.steps), "--eval-every",
                str(args.eval_every), "--threads", "1", *resume,
                *([] if resume else ["--seed", str(seed), *train_settings(args.crop)])],
               out / f"train-{tag(size, seed)}.log")
    return run


def pooled(cells: list[dict]) -> dict:
    """One size's cell over its seeds: their attempts together (each seed's cell stays in the table)."""
    return Rate(sum(c["successes"] for c in cells), sum(c["attempts"] for c in cells)).to_dict()


def evaluate(policy: str, checkpoint: Path | None, out: Path, args) -> list[dict]:
    if not (out / "results.json").is_file():
        extra = ["--checkpoint", str(checkpoint), "--tta", args.tta, "--rule", args.rule] if checkpoint else []
        _metagrasp(["evaluate", "--policy", policy, *extra, "--objects", *args.objects, "--grasps", str(args.grasps),
                    "--seed", str(args.seed), "--out", str(out), "--force"], out.with_suffix(".log"))
    return json.loads((out / "results.json").read_text())["results"]


def plot(rows: dict, seeds: dict, baseline: dict, path: Path) -> None:
    """Success against size per object set, intervals as bars, the baseline's interval as a band; with
    several training seeds, the line joins their pooled rates and each seed is a hollow dot."""
    sets = list(baseline)
    several = any(len(by_seed) > 1 for by_seed in seeds.values())
    w, h, m = 360 * len(sets), 380, 60
    img = np.full((h, w, 3), 255, np.uint8)
    sizes = sorted(rows)
    lx = np.log10(sizes)
    x_lo, x_hi = lx.min() - 0.15, lx.max() + 0.15
    for j, name in enumerate(sets):
        x0, x1, y0, y1 = j * 360 + m, (j + 1) * 360 - 20, 40, h - m

        def X(v):
            return int(x0 + (np.log10(v) - x_lo) / (x_hi - x_lo) * (x1 - x0))

        def Y(r):
            return int(y1 - r * (y1 - y0))

        b = baseline[name]
        cv2.rectangle(img, (x0, Y(b["ci95"][1])), (x1, Y(b["ci95"][0])), (255, 225, 200), -1)
        cv2.line(img, (x0, Y(b["rate"])), (x1, Y(b["rate"])), (200, 120, 40), 2, cv2.LINE_AA)
        for r in range(0, 11, 2):
            cv2.line(img, (x0 - 4, Y(r / 10)), (x0, Y(r / 10)), (0, 0, 0), 1)
            cv2.putText(img, f"{r * 10}", (x0 - 30, Y(r / 10) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                        cv2.LINE_AA)
        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        pts = []
        for s in sizes:
            r = rows[s][name]
            cv2.line(img, (X(s), Y(r["ci95"][0])), (X(s), Y(r["ci95"][1])), (60, 60, 200), 1, cv2.LINE_AA)
            pts.append((X(s), Y(r["rate"])))
            label = f"{s / 1000:g}k" if s >= 1000 else str(s)
            cv2.putText(img, label, (X(s) - 12, y1 + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
            if several:
                for c in seeds[s].values():
                    cv2.circle(img, (X(s), Y(c[name]["rate"])), 5, (40, 40, 200), 1, cv2.LINE_AA)
        cv2.polylines(img, [np.array(pts, np.int32)], False, (40, 40, 200), 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 4, (40, 40, 200), -1, cv2.LINE_AA)
        cv2.putText(img, f"{name}: success % vs training episodes", (x0, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
        legend = ("network, 95% CI (o: one seed) / antipodal (band)" if several
                  else "network (blue, 95% CI) / antipodal (orange band)")
        cv2.putText(img, legend, (x0, h - 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.38, (90, 90, 90), 1, cv2.LINE_AA)
    write_png(path, img)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, metavar="SIZE=COLLECTION",
                   help="training-set size and the collection folder (or shard) of that many episodes")
    p.add_argument("--steps", type=int, default=10000, help="the fixed budget: steps of 8 per run (default 10000)")
    p.add_argument("--crop", type=int, default=CROP,
                   help=f"train --crop (default {CROP}, the recipe's; 0 whole images)")
    p.add_argument("--train-seeds", type=at_least(0), nargs="+", default=[0], metavar="S",
                   help="training seeds, one training per size and seed (default 0); with several, a size's cell "
                        "pools its seeds' attempts and the table lists each seed")
    p.add_argument("--eval-every", type=int, default=2000, help="validation every N steps (best.pt; default 2000)")
    p.add_argument("--objects", nargs="+", default=["household"], help="evaluation sets (default household)")
    p.add_argument("--grasps", type=int, default=3, help="attempts per object (default 3)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (default 0)")
    p.add_argument("--tta", choices=TTA, default="flip",
                   help="the network's test-time augmentation in evaluation (default flip, as the headline table)")
    p.add_argument("--rule", choices=RULES, default="argmax",
                   help="the network's decision rule in evaluation (default argmax, the paper's)")
    p.add_argument("--parallel", type=int, default=2, help="trainings side by side, one thread each (default 2)")
    p.add_argument("--out", required=True, help="folder for runs, evaluations and the curve")
    args = p.parse_args(argv)
    pairs = {}
    for item in args.data:
        size, _, data = item.partition("=")
        if not size.isdigit() or not data:
            p.error(f"--data {item}: expected SIZE=COLLECTION")
        pairs[int(size)] = data
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    train_seeds = list(dict.fromkeys(args.train_seeds))
    jobs = [(size, seed) for size in pairs for seed in train_seeds]
    with ThreadPoolExecutor(args.parallel) as pool:
        runs = dict(zip(jobs, pool.map(lambda j: train(*j, pairs[j[0]], out, args), jobs)))
        suffix = "" if args.rule == "argmax" else f"-{args.rule}"  # argmax keeps the folders of earlier curves
        evals = dict(zip(runs, pool.map(lambda j: evaluate("network", runs[j] / "best.pt",
                                                           out / f"eval-{tag(*j)}{suffix}", args), runs)))
        base = evaluate("antipodal", None, out / "eval-antipodal", args)
    seeds = {s: {seed: {r["set"]: r["success"] for r in evals[s, seed]} for seed in train_seeds} for s in pairs}
    baseline = {r["set"]: r["success"] for r in base}
    sets = list(baseline)
    rows = {s: {n: pooled([c[n] for c in by_seed.values()]) for n in sets} for s, by_seed in seeds.items()}

    def cell(c):
        return f"{Rate(c['successes'], c['attempts']).cell()} ({c['successes']}/{c['attempts']})"

    several = len(train_seeds) > 1
    lines = [f"| training episodes | {' | '.join(sets)} |", "|---|" + "---|" * len(sets)]
    for s in sorted(rows):
        lines.append(f"| {s:,}{' (seeds pooled)' if several else ''} | {' | '.join(cell(rows[s][n]) for n in sets)} |")
        if several:
            lines += [f"| {s:,}, seed {seed} | {' | '.join(cell(c[n]) for n in sets)} |"
                      for seed, c in seeds[s].items()]
    lines += [f"| antipodal (no training) | {' | '.join(cell(baseline[n]) for n in sets)} |"]
    write_text(out / f"curve{suffix}.md", "\n".join(lines) + "\n")
    write_json(out / f"curve{suffix}.json", {"options": vars(args), "network": rows, "antipodal": baseline,
                                             "seeds": {s: {str(k): v for k, v in c.items()} for s, c in seeds.items()}})
    plot(rows, seeds, baseline, out / f"curve{suffix}.png")
    print("\n".join(lines))
    print(f"wrote {out / f'curve{suffix}.png'}, {out / f'curve{suffix}.md'}, {out / f'curve{suffix}.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
