"""Where a network's 16-rotation argmax lands on real collected images, and what its maps look like.

A baseline that grasps below random is first a question of *where* it grasps: on the object, on
the table, or on the image border. For each of the first N episodes' pre-grasp images the tool
runs the policy's own inference (:func:`mgmodel.infer.predict`, argmax over 16 × H × W) and
counts the picks that land on the object mask (dilated by ``--near`` px), within 3 px of the
image's edge, and elsewhere on the table. One row per model in the picture: the heat map of its
argmax positions over the N images, then the chosen orientation's maps on three of them (green
graspable, red ungraspable, blue background). ``untrained:ARCH`` stands for a freshly initialised
network of that arch (seed 0), the baseline of the counts.

    .venv/bin/python tools/mag_diagnose.py --data /tmp/mag/data --episodes 50 \\
        --model untrained:mag mag=runs/mag/best.pt:noedge mag-bg=runs/mag-bg/best.pt \\
        --out docs/mag_before_after.png --json /tmp/mag/diagnose.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mgdata.datasets.dataset import expand_inputs  # noqa: E402
from mgdata.errors import DataError  # noqa: E402
from mgdata.zarr import open_shard  # noqa: E402
from mgmodel.checkpoint import load_model  # noqa: E402
from mgmodel.infer import draw_affordance, predict, write_image  # noqa: E402
from mgmodel.nets import build_model  # noqa: E402

BORDER_PX = 3


def load(spec: str) -> tuple[str, torch.nn.Module]:
    """``NAME=CKPT``, a bare checkpoint path (named after its run folder) or ``untrained:ARCH``;
    a trailing ``:noedge`` keeps inference's edge band off (the argmax before that mask)."""
    spec, noedge = (spec[:-len(":noedge")], True) if spec.endswith(":noedge") else (spec, False)
    if spec.startswith("untrained:"):
        arch = spec.split(":", 1)[1]
        torch.manual_seed(0)
        name, model = f"untrained {arch}", build_model(arch, "small").eval()
    else:
        name, _, path = spec.rpartition("=")
        model, _ = load_model(path)
        name = name or Path(path).parent.name
    if noedge:
        model.edge_px = 0
        name += " (no edge mask)"
    return name, model


def episodes(paths: list[str], n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for shard in expand_inputs(paths):
        s = open_shard(shard)
        for e in s.iter_episodes():
            out.append((e.pre_rgb, e.pre_mask))
            if len(out) == n:
                return out
    if not out:
        raise DataError(f"{' '.join(paths)}: no episodes")
    return out


def diagnose(model: torch.nn.Module, images: list[tuple[np.ndarray, np.ndarray]], near: int) -> dict:
    """Counts of where the argmax lands, the positions themselves and three example predictions."""
    kernel = np.ones((2 * near + 1, 2 * near + 1), np.uint8)
    h, w = images[0][0].shape[:2]
    heat = np.zeros((h, w), np.float32)
    on_object = border = 0
    scores, examples = [], []
    for i, (rgb, mask) in enumerate(images):
        pred = predict(model, rgb, return_maps=i < 3)
        grown = cv2.dilate(mask.astype(np.uint8), kernel) > 0
        edge = min(pred.u, pred.v, w - 1 - pred.u, h - 1 - pred.v) < BORDER_PX
        on_object += bool(grown[pred.v, pred.u])
        border += edge and not grown[pred.v, pred.u]
        heat[pred.v, pred.u] += 1
        scores.append(pred.score)
        if i < 3:
            examples.append(draw_affordance(rgb, pred.maps[pred.angle_index], pred, length_px=42))
    n = len(images)
    return dict(n=n, on_object=on_object, border=border, table=n - on_object - border,
                mean_score=float(np.mean(scores)), heat=heat, examples=examples)


def heat_tile(heat: np.ndarray) -> np.ndarray:
    """Argmax positions over all the images, blurred to be visible, in red on dark grey (the images'
    objects lie in different places, so no one image is drawn under them)."""
    blurred = cv2.GaussianBlur(heat, (0, 0), 2.0)
    level = blurred / max(float(blurred.max()), 1e-9)
    tile = np.full((*heat.shape, 3), 50, np.float32)
    tile[..., 0] = np.clip(tile[..., 0] + 255 * level, 0, 255)
    tile = tile.astype(np.uint8)
    for v, u in zip(*np.nonzero(heat)):
        cv2.circle(tile, (int(u), int(v)), 2, (255, 255, 0), -1)
    return tile


def picture(rows: list[tuple[str, dict]], images) -> np.ndarray:
    h, w = images[0][0].shape[:2]
    band = 18
    out = []
    for name, r in rows:
        tiles = [heat_tile(r["heat"]), *r["examples"]]
        strip = np.full((h + band, len(tiles) * (w + 4), 3), 255, np.uint8)
        for j, t in enumerate(tiles):
            strip[band:band + h, j * (w + 4):j * (w + 4) + w] = t
        text = (f"{name}: argmax on object {r['on_object']}/{r['n']}, border {r['border']}, "
                f"table {r['table']}, mean p {r['mean_score']:.2f}")
        cv2.putText(strip, text, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        out.append(strip)
    return np.concatenate(out, axis=0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="episode shards or a collection folder")
    p.add_argument("--model", nargs="+", required=True,
                   help="NAME=CKPT, CKPT or untrained:ARCH, one row each; append :noedge to switch the edge mask off")
    p.add_argument("--episodes", type=int, default=50, help="images to diagnose (default 50)")
    p.add_argument("--near", type=int, default=3, help="px the object mask is grown by (default 3)")
    p.add_argument("--out", help="picture (PNG) of the heat maps and example maps")
    p.add_argument("--json", help="write the counts here")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        images = episodes(args.data, args.episodes)
        rows = []
        for spec in args.model:
            name, model = load(spec)
            rows.append((name, diagnose(model, images, args.near)))
            r = rows[-1][1]
            print(f"{name}: on object {r['on_object']}/{r['n']}, border {r['border']}, table {r['table']}, "
                  f"mean argmax p {r['mean_score']:.3f}")
        if args.out:
            write_image(args.out, picture(rows, images))
        if args.json:
            keys = ("n", "on_object", "border", "table", "mean_score")
            Path(args.json).write_text(json.dumps({n: {k: r[k] for k in keys} for n, r in rows}, indent=1))
    except DataError as e:
        print(f"mag_diagnose: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
