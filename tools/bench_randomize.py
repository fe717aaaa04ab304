#!/usr/bin/env python3
"""Collection speed with domain randomization against without, measured in the same run, and the cost of a
table swap against a scene rebuild.

Two collectors (``--randomize none`` and the profile under test, otherwise the same configuration) live in one
process and run blocks of trials interleaved, so machine load hits both alike. Target: randomized ≥ 0.9× none.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("LP_NUM_THREADS", "1")  # as a collection worker runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=60, help="trials per collector (default 60)")
    ap.add_argument("--block", type=int, default=10, help="trials per interleaved block (default 10)")
    ap.add_argument("--objects", default="train", help="object set (default train)")
    ap.add_argument("--image-size", type=int, default=224, help="image side (default 224)")
    ap.add_argument("--randomize", default="standard", help="profile under test (default standard)")
    args = ap.parse_args()

    from mgrobot.collect import CollectConfig, Collector
    from mgrobot.sim.randomize import TABLE_FAMILIES, table_texture
    from mgrobot.sim.scene import GraspScene, SceneConfig

    common = dict(objects=args.objects, samples=args.trials, image_size=args.image_size)
    runs = {"none": Collector(CollectConfig(randomize="none", **common)),
            args.randomize: Collector(CollectConfig(randomize=args.randomize, **common))}
    seconds = dict.fromkeys(runs, 0.0)
    for c in runs.values():
        c.warm_up()
    knobs = runs[args.randomize].randomization
    tables = [(f, k) for f in knobs.table_families for k in range(knobs.table_variants)] if knobs else []
    t = time.perf_counter()
    for family, variant in tables:  # what a long collection pays once: every table made and uploaded
        runs[args.randomize].scene.set_table(table_texture(family, variant), (1, 1, 1), key=f"{family}-{variant}")
    first_use = time.perf_counter() - t
    for start in range(0, args.trials, args.block):
        for name, c in runs.items():
            t = time.perf_counter()
            for episode_id in range(start, min(start + args.block, args.trials)):
                c.trial(episode_id)
            seconds[name] += time.perf_counter() - t
    rate = {name: args.trials / s for name, s in seconds.items()}
    # randomized images move the grasp pixels, so the two runs grasp differently and step physics a different
    # number of times: the fair figure also prices the physics at the same steps
    fair = {}
    for name, c in runs.items():
        sim = c.sim_totals()
        other_s = seconds[name] - sim["physics_s"]
        fair[name] = sim["physics_s"] / sim["steps"]
        print(f"{name:>12}: {rate[name]:.2f} trials/s ({seconds[name]:.1f} s for {args.trials}; physics "
              f"{sim['physics_s']:.1f} s for {sim['steps']} steps, render {sim['render_s']:.1f} s for "
              f"{sim['renders']} renders, everything else {other_s:.1f} s)")
        fair[name] = (other_s, sim["steps"])
    steps = fair["none"][1]
    step_s = runs["none"].sim_totals()["physics_s"] / steps
    same = {name: args.trials / (other + steps * step_s) for name, (other, _) in fair.items()}
    print(f"ratio {args.randomize}/none: {rate[args.randomize] / rate['none']:.3f} as run; "
          f"{same[args.randomize] / same['none']:.3f} at the same physics steps (target ≥ 0.9)")

    print(f"first use of the {len(tables)} tables (made and uploaded once per worker, before the timed trials): "
          f"{first_use:.1f} s")
    scene = runs["none"].scene
    n = 40
    t = time.perf_counter()
    for k in range(n):
        scene.set_table(table_texture.__wrapped__(TABLE_FAMILIES[k % len(TABLE_FAMILIES)], 10_000 + k), (1, 1, 1))
    fresh = (time.perf_counter() - t) / n
    t = time.perf_counter()
    for k in range(n):
        scene.set_table(table_texture(TABLE_FAMILIES[k % len(TABLE_FAMILIES)], 0), (1, 1, 1))
    cached = (time.perf_counter() - t) / n
    t = time.perf_counter()
    rebuilt = GraspScene(SceneConfig(image_size=args.image_size, texture_id="wood"))
    rebuild = time.perf_counter() - t
    del rebuilt
    print(f"table swap: {fresh * 1e3:.1f} ms with a new texture generated, {cached * 1e3:.1f} ms cached; "
          f"scene rebuild {rebuild * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
