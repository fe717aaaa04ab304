"""What random resting poses cost: settling per placement, fallbacks per set, collector trials/s.

Two measurements, each against its broadest-side-down baseline in the same run:

1. placements: every model of each set dropped ``--drops`` times per rest in one bare scene
   (no gripper, no render); physics steps and wall time per placement, and the share of random
   drops that fell back to broadest side down (still moving after the bound, or out of the workspace);
2. trials: two warm collectors in this process, one per rest, run the same episode ids on the
   train set (trials and re-drawn unconfirmed ones, nothing recorded), interleaved round by round
   (random, broadest, then broadest, random, ...) so the machine's drift hits both alike.

    .venv/bin/python tools/bench_rest.py
    .venv/bin/python tools/bench_rest.py --drops 5 --trials 64 --rounds 4
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from mgrobot.collect import CollectConfig, Collector, WorkerStats  # noqa: E402
from mgrobot.sim.constants import RESTS  # noqa: E402


def placements(sets: list[str], drops: int, image_size: int) -> list[tuple]:
    """(set, rest, placements, steps per placement, ms per placement, fallbacks) for each set and rest."""
    from mgrobot.sim.layouts import place_object
    from mgrobot.sim.objects import object_set
    from mgrobot.sim.scene import GraspScene, SceneConfig

    scenes = {rest: GraspScene(SceneConfig(image_size, rest=rest)) for rest in RESTS}
    rows = []
    for name in sets:
        models = object_set(name)
        for rest, scene in scenes.items():
            steps, fallbacks = scene.stats.steps, scene.stats.rest_fallbacks
            t = time.perf_counter()
            for k in range(drops):
                for i, model in enumerate(models):
                    place_object(scene, scene.set_object(model), np.random.default_rng([k, i]))
            n = drops * len(models)
            rows.append((name, rest, n, (scene.stats.steps - steps) / n, 1e3 * (time.perf_counter() - t) / n,
                         scene.stats.rest_fallbacks - fallbacks))
    return rows


def trials(objects: str, count: int, rounds: int, image_size: int, profile: str) -> dict:
    """Totals per rest of ``rounds`` interleaved rounds of ``count`` episodes each, on the same ids."""
    collectors = {}
    for rest in RESTS:
        c = Collector(CollectConfig(objects=objects, samples=10**9, image_size=image_size, profile=profile,
                                    rest=rest))
        c.warm_up()
        collectors[rest] = c
    totals = {rest: {"trials": 0, "wall_s": 0.0, "steps": 0, "drops": 0, "rest_fallbacks": 0} for rest in RESTS}
    ratios = []
    for r in range(rounds):
        ids = range(r * count, (r + 1) * count)
        rate = {}
        for rest in (RESTS if r % 2 == 0 else RESTS[::-1]):
            c, stats, before = collectors[rest], WorkerStats(), collectors[rest].sim_totals()
            t = time.perf_counter()
            for i in ids:
                c.episode(i, stats)
            wall = time.perf_counter() - t
            rate[rest] = stats.trials / wall
            after = c.sim_totals()
            tot = totals[rest]
            tot["trials"] += stats.trials
            tot["wall_s"] += wall
            for key in ("steps", "drops", "rest_fallbacks"):
                tot[key] += after[key] - before[key]
        ratios.append(rate["random"] / rate["broadest"])
    return {"totals": totals, "ratios": ratios}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Settling cost and fallbacks of random resting poses, and collector "
                                             "trials/s with random against broadest rests in the same run.")
    ap.add_argument("--sets", default="train,household,adversarial", help="comma-separated embedded sets")
    ap.add_argument("--drops", type=int, default=3, help="placements per model, set and rest (default 3)")
    ap.add_argument("--trials", type=int, default=48, help="episodes per round and rest (default 48)")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (default 2)")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--profile", choices=("default", "fast"), default="default")
    ap.add_argument("--objects", default="train", help="the collectors' object set (default train)")
    args = ap.parse_args(argv)
    os.environ.setdefault("LP_NUM_THREADS", "1")
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start")

    print(f"{'set':>12} {'rest':>9} {'drops':>6} {'steps':>6} {'ms':>6} {'fallbacks':>10}")
    for name, rest, n, steps, ms, fallbacks in placements(args.sets.split(","), args.drops, args.image_size):
        share = f"{fallbacks} ({100 * fallbacks / n:.1f} %)" if rest == "random" else "-"
        print(f"{name:>12} {rest:>9} {n:>6} {steps:>6.1f} {ms:>6.2f} {share:>10}")
    print("steps / ms: physics steps and wall time per placement (drop and settle; a fallback's second "
          "placement included)")

    if args.trials and args.rounds:
        out = trials(args.objects, args.trials, args.rounds, args.image_size, args.profile)
        print(f"\ncollector on {args.objects} ({args.image_size} px, profile {args.profile}, no recording), "
              f"{args.rounds} rounds x {args.trials} episodes per rest:")
        print(f"{'rest':>9} {'trials':>6} {'wall s':>7} {'trials/s':>8} {'steps/trial':>11} {'fallbacks':>10}")
        for rest, t in out["totals"].items():
            share = f"{t['rest_fallbacks']}/{t['drops']}" if rest == "random" else "-"
            print(f"{rest:>9} {t['trials']:>6} {t['wall_s']:>7.1f} {t['trials'] / t['wall_s']:>8.2f} "
                  f"{t['steps'] / t['trials']:>11.1f} {share:>10}")
        r = out["ratios"]
        print(f"random / broadest trials/s: {sorted(r)[len(r) // 2]:.3f} (median of the rounds' ratios; "
              f"each round {', '.join(f'{x:.3f}' for x in r)})")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
