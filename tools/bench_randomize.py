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
    # the camera jitter moves the masks, hence the grasp pixels, so a run with it grasps (and steps physics)
    # differently from "none"; the same profile with the camera fixed grasps exactly alike: its ratio is the
    # pure cost of the other knobs
    fixed = f"{args.randomize},camera_height_jitter=0,camera_tilt_deg=0"
    profiles = {"none": "none", args.randomize: args.randomize, "camera fixed": fixed}
    runs = {name: Collector(CollectConfig(randomize=spec, **common)) for name, spec in profiles.items()}
    seconds = dict.fromkeys(runs, 0.0)
    knobs = runs[args.randomize].randomization
    tables = [(f, k) for f in knobs.table_families for k in range(knobs.table_variants)] if knobs else []
    t = time.perf_counter()
    for name in (args.randomize, "camera fixed"):
        scene = runs[name].scene
        for family, variant in tables:  # what a long collection pays once per worker: every table made
            scene.appearance.set_table(table_texture(family, variant), (1, 1, 1), key=f"{family}-{variant}")
            scene.observe()  # the upload happens at the first render that shows it
        scene.appearance.reset()
    first_use = (time.perf_counter() - t) / 2
    for c in runs.values():
        c.warm_up()  # the time totals start here
    for start in range(0, args.trials, args.block):
        for name, c in runs.items():
            t = time.perf_counter()
            for episode_id in range(start, min(start + args.block, args.trials)):
                c.trial(episode_id)
            seconds[name] += time.perf_counter() - t
    rate = {name: args.trials / s for name, s in seconds.items()}
    for name, c in runs.items():
        sim = c.sim_totals()
        print(f"{name:>12}: {rate[name]:.2f} trials/s ({seconds[name]:.1f} s for {args.trials}; physics "
              f"{sim['physics_s']:.1f} s for {sim['steps']} steps, render {sim['render_s']:.1f} s for "
              f"{sim['renders']} renders)")
    base = runs["none"].sim_totals()
    step_s = base["physics_s"] / base["steps"]
    for name in (args.randomize, "camera fixed"):
        sim = runs[name].sim_totals()
        same = seconds[name] - sim["physics_s"] + base["steps"] * step_s  # its physics priced at none's steps
        print(f"ratio {name}/none: {rate[name] / rate['none']:.3f} as run; "
              f"{seconds['none'] / same:.3f} at the same physics steps (target ≥ 0.9)")

    print(f"first use of the {len(tables)} tables (made once per worker, before the timed trials): "
          f"{first_use:.1f} s")
    looks = runs["none"].scene.appearance
    n = 40
    t = time.perf_counter()
    for k in range(n):
        looks.set_table(table_texture.__wrapped__(TABLE_FAMILIES[k % len(TABLE_FAMILIES)], 10_000 + k), (1, 1, 1))
    fresh = (time.perf_counter() - t) / n
    t = time.perf_counter()
    for k in range(n):
        looks.set_table(table_texture(TABLE_FAMILIES[k % len(TABLE_FAMILIES)], 0), (1, 1, 1))
    cached = (time.perf_counter() - t) / n
    t = time.perf_counter()
    rebuilt = GraspScene(SceneConfig(image_size=args.image_size, texture_id="wood"))
    rebuild = time.perf_counter() - t
    del rebuilt
    print(f"table swap: {fresh * 1e3:.1f} ms with a new texture generated, {cached * 1e3:.1f} ms made before; "
          f"scene rebuild {rebuild * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
