"""The verbs mgmodel owns: train, predict. Handlers import torch lazily (``metagrasp --help`` stays fast)."""

from __future__ import annotations

import argparse

from mgdata.cliargs import at_least
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train the affordance network (or MAG) from Zarr shards",
        description="Train from episode shards (optionally with the 22x augmentation on the fly) or materialized "
                    "augmented shards. Plain SGD, lr 1e-3 decayed by --decay every --decay-steps (applied per step), "
                    "batch 8; validation on held-out objects every epoch (or --eval-every steps). Writes RUN/last.pt, "
                    "RUN/best.pt, RUN/metrics.jsonl and RUN/curves.png. Under torchrun it trains with DDP "
                    "(--batch is the global batch). With --resume the run continues exactly where RUN/last.pt "
                    "left it: options left out come from the checkpoint, and options that define the run (data, "
                    "network, optimizer, batch, split, seed) cannot change.")
    p.add_argument("--data", nargs="+", metavar="SHARD", help="Zarr shard(s): episode or augmented (path or URL)")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder (created; must not hold a run unless --resume)")
    p.add_argument("--preset", choices=("small", "full"), help="network size (default small; full = ResNet-50)")
    p.add_argument("--arch", choices=("metagrasp", "mag", "mag-bg"), help="network (default metagrasp)")
    p.add_argument("--input-noise", type=float, metavar="SIGMA",
                   help="multiply the normalised input by N(1, SIGMA) in training (default 0; official 0.01)")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--epochs", type=_positive, help="passes over the training items (default 1)")
    length.add_argument("--steps", type=_positive, help="optimizer steps in total (counting resumed ones)")
    p.add_argument("--batch", type=_positive, help="global batch size (default 8)")
    p.add_argument("--balanced", action="store_true", default=None,
                   help="each batch half positives, half negatives (official: --batch 16 --balanced)")
    p.add_argument("--augment", nargs="?", const="random", choices=("none", "random", "all"),
                   help="22x augmentation of episode shards on the fly (flip x -5..+5 deg): 'random' (the default "
                        "when given) one variant per sample and epoch, 'all' every variant (22x longer epochs)")
    p.add_argument("--lr", type=float, help="learning rate (default 1e-3)")
    p.add_argument("--momentum", type=float, help="SGD momentum (default 0: plain SGD, as the official release)")
    p.add_argument("--decay", type=float, help="lr decay factor (default 0.77)")
    p.add_argument("--decay-steps", type=_positive, help="steps per --decay factor (default 200000, official)")
    p.add_argument("--reduction", choices=("official", "labeled", "weight", "sum"),
                   help="loss normalisation (default official: sum / (B*H*W*3))")
    p.add_argument("--no-clip", dest="clip", action="store_false", default=None,
                   help="no probability clip in the loss (official: [0.001, 0.999], which gives a pixel past it no "
                        "gradient: a segment pixel the background has swamped never recovers)")
    p.add_argument("--val-fraction", type=float, help="share of samples whose objects are held out (default 0.15)")
    p.add_argument("--split", choices=("scene", "target"),
                   help="held-out objects: scene (default) keeps every object of a scene on one side; target holds "
                        "out grasped objects only, for pile data whose scenes chain all objects together")
    p.add_argument("--seed", type=_nonneg, help="initialisation, split and batch order (default 0)")
    p.add_argument("--image-size", type=_positive, help="pad the images (table grey, background) to this square, as the "
                   "official release pads 200² to 288² (default: the shards' size; smaller is refused)")
    p.add_argument("--threads", type=_positive, help="torch CPU threads (default: torch's)")
    p.add_argument("--workers", type=_nonneg, help="data loader processes (default 0: in the main process)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="default auto: CUDA if present")
    p.add_argument("--amp", choices=("auto", "off", "bf16", "fp16"),
                   help="mixed precision on CUDA (auto: bf16 where supported, else fp16 with loss scaling)")
    p.add_argument("--eval-every", type=_positive, metavar="STEPS", help="evaluate every STEPS (default: each epoch)")
    p.add_argument("--save-every", type=_positive, metavar="STEPS", help="write last.pt every STEPS (default 500)")
    p.add_argument("--predict-episodes", type=_nonneg, metavar="N",
                   help="held-out positives checked with full 16-rotation inference at each evaluation (default 16)")
    p.add_argument("--radius", type=_nonneg, help="pixel tolerance of the grasp-point checks (default 3)")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN from RUN/last.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)

    p = sub.add_parser(
        "predict", help="affordance maps and the best grasp for one image",
        description="Run 16-rotation inference with a trained checkpoint on an RGB image (PNG/JPEG) and write the "
                    "affordance maps of the chosen orientation in the paper's colours (green graspable, red "
                    "ungraspable, blue background) with the grasp drawn; --grid writes all 16 orientations. Prints "
                    "u v angle_index angle_deg score. The image must have the size the network was trained at, "
                    "unless --size-mismatch says to resize it (the grasp is mapped back to the original pixels) or "
                    "to run at its own size (the network is fully convolutional; right only at the same mm/px).")
    p.add_argument("image", metavar="IMAGE", help="RGB image file (PNG or JPEG)")
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="RUN/best.pt or RUN/last.pt")
    p.add_argument("--out", required=True, metavar="MAPS.png", help="output picture")
    p.add_argument("--grid", action="store_true", help="write the 16 orientations as a grid")
    p.add_argument("--size-mismatch", choices=("refuse", "resize", "native"), default="refuse",
                   help="image not at the trained size: refuse (default), resize to it, or run at native size")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--json", action="store_true", help="print the grasp as JSON")
    p.set_defaults(func=_predict)


_positive, _nonneg = at_least(1), at_least(0)


def _train(args) -> int:
    from dataclasses import fields

    from mgmodel.train import TrainConfig, train

    same = {f.name for f in fields(TrainConfig)} - {"out", "data", "progress"}  # argparse dest = field name
    cfg = TrainConfig(out=args.out, data=tuple(args.data) if args.data else None,
                      progress=False if args.no_progress else None, **{name: getattr(args, name) for name in same})
    result = train(cfg)
    m = result["metrics"] or {}
    if m:
        rot = next((k for k in m if k.startswith("rot_precision_r")), None)
        print(f"step {result['step']}: val_loss {m['val_loss']:.4f}, grasp-point precision "
              f"{m['grasp_point_precision']:.3f} (aligned), {m.get(rot, float('nan')):.3f} "
              f"(16 rotations, {rot and rot[len('rot_precision_r'):]} px, {m.get('rot_samples', 0)} samples); "
              f"run in {args.out}")
    return 0


def _predict(args) -> int:
    result = predict_file(args.image, args.checkpoint, args.out, grid=args.grid, size_mismatch=args.size_mismatch,
                          device=args.device)
    if args.json:
        import json

        print(json.dumps(result))
    else:
        print(f"u {result['u']} v {result['v']} angle_index {result['angle_index']} "
              f"angle_deg {result['angle_deg']:.1f} score {result['score']:.4f}")
    print(f"maps: {args.out}", file=sys.stderr)
    return 0


def load_image(path: str):
    """An RGB uint8 image from a PNG/JPEG file (grey or 16-bit files are converted, alpha dropped)."""
    import os

    import cv2

    from mgdata.errors import DataError

    if not os.path.exists(path):
        raise DataError(f"{path}: no such image file")
    if os.path.isdir(path):
        raise DataError(f"{path}: is a folder; pass an image file (PNG or JPEG)")
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{path}: not a readable image (PNG or JPEG expected)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def predict_file(image_path: str, checkpoint: str, out: str, grid: bool = False, size_mismatch: str = "refuse",
                 device: str = "auto") -> dict:
    """Load, check the size, predict, write the picture; the grasp in the original image's pixels.

    The trained size is the shards' image size the checkpoint records (the network's input may be
    larger: ``--image-size`` pads, and so does this, the same way). ``size_mismatch``: an image
    of another size is refused (default: the network's pixel scale is only right at the trained
    resolution), resized to the trained size (``resize``: the grasp pixel and angle are mapped
    back to the original image, the maps are drawn resized back), or run as it is (``native``:
    fully convolutional; right only when the mm per pixel is the same).
    """
    import math
    import os
    from dataclasses import replace

    import cv2
    import numpy as np
    import torch

    from mgdata.errors import DataError

    from mgmodel.checkpoint import load_model
    from mgmodel.loader import pad_image
    from mgmodel.infer import predict, prediction_grid

    image = load_image(image_path)
    if device == "cuda" and not torch.cuda.is_available():
        raise DataError("device: cuda asked for, but torch sees no CUDA device; use --device cpu or auto")
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise DataError(f"{out}: the folder {folder} does not exist")
    dev = "cuda" if device in ("auto", "cuda") and torch.cuda.is_available() else "cpu"
    model, ckpt = load_model(checkpoint, dev)
    size = ckpt["model_config"].input_size
    th, tw = (ckpt.get("data") or {}).get("image_size") or (size, size)
    h, w = image.shape[:2]
    sx = sy = 1.0
    top = left = 0
    net_image = image
    if (h, w) != (th, tw) and size_mismatch == "refuse":
        raise DataError(f"{image_path}: image is {w}x{h}, the network was trained on {tw}x{th} images; "
                        f"pass --size-mismatch resize (or native) to run anyway")
    if (h, w) != (th, tw) and size_mismatch == "resize":
        net_image = cv2.resize(image, (tw, th), interpolation=cv2.INTER_AREA)
        sx, sy = w / tw, h / th
    if net_image.shape[:2] == (th, tw) and (th, tw) != (size, size):
        top, left = (size - th) // 2, (size - tw) // 2
        net_image = pad_image(net_image, size, (top, left))
    pred = predict(model, net_image, return_maps=True)
    nh, nw = net_image.shape[:2] if (top, left) == (0, 0) else (th, tw)
    if (top, left) != (0, 0):  # the best grasp inside the camera's image, not on the padding
        g = pred.maps[:, 0, top:top + nh, left:left + nw]
        k, vv, uu = np.unravel_index(int(np.argmax(g)), g.shape)
        pred = replace(pred, u=int(uu) + left, v=int(vv) + top, angle_index=int(k),
                       angle=float(k * 2 * math.pi / len(pred.maps)), score=float(g[k, vv, uu]))
    u = int(min(w - 1, max(0, round((pred.u - left + 0.5) * sx - 0.5))))
    v = int(min(h - 1, max(0, round((pred.v - top + 0.5) * sy - 0.5))))
    angle = math.atan2(math.sin(pred.angle) * sy, math.cos(pred.angle) * sx) % (2 * math.pi)
    if grid:
        picture = prediction_grid(net_image, pred)
    else:
        maps = pred.maps[pred.angle_index][:, top:top + nh, left:left + nw]
        if maps.shape[1:] != (h, w):
            maps = np.stack([cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) for m in maps])
        picture = _side_by_side(image, maps, (u, v, angle),
                                f"u={u} v={v} k={pred.angle_index} ({math.degrees(angle):.1f} deg) p={pred.score:.3f}")
    try:
        ok = cv2.imwrite(out, cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    except cv2.error:
        ok = False
    if not ok:
        raise DataError(f"{out}: cannot write an image here (use a .png or .jpg name in a writable folder)")
    return {"u": u, "v": v, "angle_index": pred.angle_index, "angle_deg": math.degrees(angle), "score": pred.score,
            "image_size": [w, h], "network_size": [size, size], "resized": (sx, sy) != (1.0, 1.0)}


def _side_by_side(image, maps, grasp, caption: str, min_side: int = 224):
    """The input and its affordance maps (paper colours, grasp drawn) side by side, enlarged
    (nearest) to at least ``min_side`` px so a 64² image stays legible, with a caption strip."""
    import math

    import cv2
    import numpy as np

    from mgmodel.infer import draw_affordance

    f = max(1, math.ceil(min_side / min(image.shape[:2])))
    big = cv2.resize(image, None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST)
    big_maps = np.stack([cv2.resize(m, None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST) for m in maps])
    u, v, angle = grasp
    overlay = draw_affordance(big, big_maps, (u * f + (f - 1) // 2, v * f + (f - 1) // 2, angle))
    h, w = big.shape[:2]
    out = np.full((h + 22, 2 * w + 4, 3), 255, np.uint8)
    out[:h, :w], out[:h, w + 4:] = big, overlay
    cv2.putText(out, caption, (4, h + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return out
