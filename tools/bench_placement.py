"""How often a thin flat object is lost after a random-rest placement, and why.

Each placement drops one object with :func:`mgrobot.sim.layouts.place_object` under rest "random" (its
broadest-side-down fallback included) and then applies the test that evaluation and collection
apply before a grasp (:func:`mgrobot.sim.layouts.keep_in_view`): the object must be on the table and show
enough pixels. A lost placement is classed by cause: its origin off the table, sunk into the table
(lowest point under the table top, where the table hides it), or too few pixels for another reason.

Objects: the thin flat ones (thinnest side under ``--thin`` cm and under a fifth of the longest)
among the first ``--procedural`` generated objects, of ``--kit`` (a mesh folder, if it exists),
and a scissors-like part union built here (two 4 mm blades and two ring handles, 20 × 8 × 1 cm),
once centred and once with its origin 3 cm off its geometry, as in a scanned mesh file whose
frame is not at the object.

    nice -n 10 .venv/bin/python tools/bench_placement.py --seeds 10 --test frame      # before the fix
    nice -n 10 .venv/bin/python tools/bench_placement.py --seeds 10 --test geometry   # after
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from mgdata.errors import DataError  # noqa: E402
from mgrobot.evaluation.stats import wilson_interval  # noqa: E402
from mgrobot.sim import layouts  # noqa: E402
from mgrobot.sim.objects import ObjectModel, box, prism, ring  # noqa: E402


def scissors() -> ObjectModel:
    """A pair of open scissors as convex parts: two thin crossed blades and two ring handles."""
    blade = np.array([[0.0, -0.006], [0.11, -0.002], [0.11, 0.002], [0.0, 0.006]])
    parts = []
    for sign in (1, -1):
        c, s = math.cos(sign * 0.12), math.sin(sign * 0.12)
        turn = np.array([[c, -s], [s, c]])
        parts.append(prism(blade @ turn.T, 0.004, 0.003 if sign > 0 else 0.0))
        parts += [p + [-0.045, sign * 0.022, 0.0] for p in ring(0.012, 0.019, 0.009, segments=10)]
    parts.append(box(0.03, 0.012, 0.007, (-0.012, 0.0, 0.0035)))
    pts = np.vstack(parts)
    mid = (pts.min(0) + pts.max(0)) / 2
    hulls = [trimesh.convex.convex_hull(p - mid) for p in parts]
    verts, faces, offset = [], [], 0
    for h in hulls:
        verts.append(h.vertices)
        faces.append(h.faces + offset)
        offset += len(h.vertices)
    return ObjectModel("scissors", "bench", np.vstack(verts), np.vstack(faces), tuple(h.vertices for h in hulls),
                       0.08, (0.8, 0.2, 0.2, 1.0), source="bench:scissors")


def thin_flat(models, thin_cm: float) -> list[ObjectModel]:
    out = []
    for m in models:
        e = np.sort(m.extents)
        if e[0] < thin_cm / 100 and e[0] < e[2] / 5:
            out.append(m)
    return out


def gather(procedural: int, kit: str, thin_cm: float) -> list[ObjectModel]:
    from mgrobot.sim.objects import load_mesh_folder
    from mgrobot.sim.procedural import ProceduralSet

    centred = scissors()
    off = np.array([0.0, 0.0, 0.03], np.float32)
    shifted = dataclasses.replace(centred, id="scissors-offset", vertices=centred.vertices + off,
                                  parts=tuple(p + off for p in centred.parts), mesh_hash="")
    models = [centred, shifted] + thin_flat(ProceduralSet(procedural), thin_cm)
    if kit and Path(kit).is_dir():
        models += thin_flat(load_mesh_folder(kit, skip_bad=True), thin_cm)
    return models


def classify(scene, obj, test: str) -> str:
    """'ok', or why the object counts as lost after its placement, under the in-view ``test``: "frame"
    (the body's origin must be over the table: the test before the fix) or "geometry" (the test
    :func:`~mgrobot.sim.layouts.keep_in_view` applies: the centre of the object's bounding box)."""
    from scipy.spatial.transform import Rotation

    x, y, z = obj.pose7[:3]
    frame = max(abs(x), abs(y)) < scene.config.workspace / 2 and z > -0.01
    on = frame if test == "frame" else layouts.on_table(scene, obj)
    if obj.body.kinematic or not on:
        return "off_table"
    if scene.observe().mask(obj).sum() >= layouts.min_visible(scene):
        return "ok"
    p = obj.entity.pose
    low = (Rotation.from_quat(np.roll(p.q, -1)).apply(obj.model.vertices)[:, 2] + p.p[2]).min()
    return "sunk" if low < -0.002 else "few_pixels"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="placements per object (seeds 0..N-1)")
    ap.add_argument("--procedural", type=int, default=300, help="generated objects searched for thin flat ones")
    ap.add_argument("--kit", default="/work/shared/objects/kit", help="a mesh folder searched too (skipped if absent)")
    ap.add_argument("--thin", type=float, default=1.5, help="thinnest side under this (cm) counts as thin")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--test", choices=("frame", "geometry"), default="geometry",
                    help="the in-view test: the body's frame over the table (before the fix), or its geometry")
    args = ap.parse_args(argv)
    from mgrobot.sim.scene import GraspScene, SceneConfig

    models = gather(args.procedural, args.kit, args.thin)
    scene = GraspScene(SceneConfig(args.image_size, rest="random"))
    counts: dict[str, int] = {}
    per_object: dict[str, int] = {}
    start = time.perf_counter()
    for i, model in enumerate(models):
        obj = scene.set_object(model)
        for s in range(args.seeds):
            layouts.place_object(scene, obj, np.random.default_rng([s, i, 0x9A]))
            why = classify(scene, obj, args.test)
            counts[why] = counts.get(why, 0) + 1
            if why != "ok":
                per_object[model.id] = per_object.get(model.id, 0) + 1
    n = sum(counts.values())
    lost = n - counts.get("ok", 0)
    low, high = wilson_interval(lost, n)
    print(f"test {args.test}, {args.image_size}²: {len(models)} thin flat objects x {args.seeds} seeds = {n} "
          "random-rest placements "
          f"({time.perf_counter() - start:.0f} s), fallbacks broadest side down: {scene.stats.rest_fallbacks}")
    print(f"lost after placement: {lost} ({100 * lost / n:.1f} %, 95 % [{100 * low:.1f}, {100 * high:.1f}])  "
          + ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())))
    for k, v in sorted(per_object.items(), key=lambda kv: -kv[1]):
        print(f"  {k}: {v}/{args.seeds}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except DataError as e:
        sys.exit(f"bench_placement: error: {e}")
