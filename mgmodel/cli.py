"""The verbs mgmodel owns: train, predict; parsing and printing only. Handlers import torch lazily
(``metagrasp --help`` stays fast), the work is :mod:`mgmodel.trainer` and :mod:`mgmodel.predict`."""

from __future__ import annotations

import argparse
import os
import sys

from mgdata.cliargs import at_least
from mgdata.splits import SPLITS

from mgmodel.choices import (AMP_MODES, ARCHS, AUGMENT_CHOICES, DEVICES, INPUTS, PRESETS, REDUCTIONS, SIZE_MISMATCH,
                             TTA)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train the affordance network (or MAG) from Zarr shards",
        description="Train from episode shards (optionally with the 22x augmentation on the fly) or materialized "
                    "augmented shards. Plain SGD, lr 1e-3 decayed by --decay every --decay-steps (applied per step), "
                    "batch 8; validation on held-out objects every epoch (or --eval-every steps). Writes RUN/last.pt, "
                    "RUN/best.pt, RUN/metrics.jsonl and RUN/curves.png. Under torchrun it trains with DDP "
                    "(--batch is the global batch). With --resume the run continues exactly where RUN/last.pt "
                    "left it: options left out come from the checkpoint, and options that define the run (data, "
                    "network, optimizer, batch, split, seed) cannot change. Ctrl-C writes RUN/last.pt at the "
                    "step boundary and names the --resume command; one process trains in RUN at a time.")
    p.add_argument("--data", nargs="+", metavar="SHARD",
                   help="Zarr shard(s): episode or augmented (path or URL), or a collection folder "
                        "(collect.json beside shard-*.zarr), which stands for its shards")
    p.add_argument("--out", required=True, metavar="RUN",
                   help="run folder (created; must not hold a run unless --resume, never a file or a shard "
                        "being read)")
    p.add_argument("--preset", choices=PRESETS, help="network size (default small; full = ResNet-50)")
    p.add_argument("--arch", choices=ARCHS, help="network (default metagrasp)")
    p.add_argument("--input", choices=INPUTS,
                   help="what the network sees: rgb (default, the paper's), rgbd (colour and depth) or depth; depth "
                        "enters as height above the table with the sensor's holes filled (mgmodel.depth), and needs "
                        "shards that carry depth")
    p.add_argument("--input-noise", type=float, metavar="SIGMA",
                   help="multiply the normalised input by N(1, SIGMA) in training (default 0; official 0.01)")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--epochs", type=_positive, help="passes over the training items (default 1; at most 10^6)")
    length.add_argument("--steps", type=_positive,
                        help="optimizer steps in total (counting resumed ones; at most 10^9)")
    p.add_argument("--batch", type=_positive,
                   help="global batch size (default 8). Checked against the memory of the device before the run: "
                        "refused when what the backward pass must keep exceeds it, warned when twice that exceeds "
                        "what is free now")
    p.add_argument("--balanced", action="store_true", default=None,
                   help="each batch half positives, half negatives (official: --batch 16 --balanced)")
    p.add_argument("--augment", nargs="?", const="random", choices=AUGMENT_CHOICES,
                   help="22x augmentation of episode shards on the fly (flip x -5..+5 deg): 'random' (the default "
                        "when given) one variant per sample and epoch, 'all' every variant (22x longer epochs), 'flip' "
                        "the flip-only ablation: each sample as it is or flipped upside down, no rotation")
    p.add_argument("--lr", type=float, help="learning rate (default 1e-3)")
    p.add_argument("--momentum", type=float, help="SGD momentum (default 0: plain SGD, as the official release)")
    p.add_argument("--decay", type=float, help="lr decay factor (default 0.77)")
    p.add_argument("--decay-steps", type=_positive, help="steps per --decay factor (default 200000, official)")
    p.add_argument("--reduction", choices=REDUCTIONS,
                   help="loss normalisation (default official: sum / (B*H*W*3); for mag and mag-bg weight: "
                        "over the summed label weight)")
    p.add_argument("--no-clip", dest="clip", action="store_false", default=None,
                   help="no probability clip in the loss (official: [0.001, 0.999], which gives a pixel past it no "
                        "gradient: a segment pixel the background has swamped never recovers)")
    p.add_argument("--val-fraction", type=float, help="share of samples whose objects are held out (default 0.15)")
    p.add_argument("--split", choices=SPLITS,
                   help="held-out objects: scene (default) keeps every object of a scene on one side; target holds "
                        "out grasped objects only, for pile data whose scenes chain all objects together")
    p.add_argument("--seed", type=_nonneg, help="initialisation, split and batch order (default 0)")
    p.add_argument("--image-size", type=_positive,
                   help="pad the images (table grey, background) to this square, as the official release pads 200² "
                        "to 288² (default: the shards' size; smaller is refused)")
    p.add_argument("--crop", type=_nonneg, metavar="PX",
                   help="train on PX x PX windows, each holding its grasp at a random place at least PX/4 from the "
                        "window's edges (the network is fully convolutional: validation and inference see whole "
                        "images); fewer pixels a step, more samples a second (default 0: whole images)")
    p.add_argument("--init", metavar="CKPT",
                   help="start from the network weights of checkpoint CKPT ('pretrained': the shipped network) of "
                        "the same --arch and --preset, with a fresh optimizer and schedule: fine-tuning, e.g. on "
                        "added on-policy data (default: a fresh initialisation)")
    p.add_argument("--threads", type=_positive,
                   help="torch CPU threads (default: torch's; more than 4 per CPU is refused)")
    p.add_argument("--workers", type=_nonneg,
                   help="data loader processes (default 0: in the main process; more than 4 per CPU is refused)")
    p.add_argument("--device", choices=DEVICES, help="default auto: CUDA if present")
    p.add_argument("--amp", choices=AMP_MODES,
                   help="mixed precision on CUDA (auto: bf16 where supported, else fp16 with loss scaling)")
    p.add_argument("--eval-every", type=_positive, metavar="STEPS", help="evaluate every STEPS (default: each epoch)")
    p.add_argument("--save-every", type=_positive, metavar="STEPS", help="write last.pt every STEPS (default 500)")
    p.add_argument("--checkpoint-minutes", type=_minutes, metavar="MIN",
                   help="also write last.pt when MIN minutes have passed since the last one (default 10; "
                        "fractions allowed; 0: off), so a killed slow run loses at most that much")
    p.add_argument("--predict-episodes", type=_nonneg, metavar="N",
                   help="held-out positives checked with full 16-rotation inference at each evaluation (default 16)")
    p.add_argument("--radius", type=_nonneg, help="pixel tolerance of the grasp-point checks (default 3)")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN from RUN/last.pt")
    p.add_argument("--log-every", type=_positive, metavar="STEPS",
                   help="when the output is not a terminal (a log file, a pipe), print a progress line every STEPS "
                        "(default 50; a terminal gets a bar)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or lines")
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
    p.add_argument("--checkpoint", required=True, metavar="CKPT",
                   help="RUN/best.pt or RUN/last.pt, or 'pretrained' (the shipped network)")
    p.add_argument("--out", required=True, metavar="MAPS.png",
                   help="output picture (.png or .jpg, in an existing folder; never the input image; an existing "
                        "file only with --force; written to a temporary name and renamed)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--grid", action="store_true", help="write the 16 orientations as a grid")
    p.add_argument("--depth", metavar="FILE",
                   help="the depth image of IMAGE, for a checkpoint trained with --input rgbd or depth: .npy of float "
                        "metres or a 16-bit PNG of millimetres, 0 where the sensor gave no reading (refused for an "
                        "rgb checkpoint, which would ignore it)")
    p.add_argument("--size-mismatch", choices=SIZE_MISMATCH, default="refuse",
                   help="image not at the trained size: refuse (default), resize to it, or run at native size")
    p.add_argument("--device", choices=DEVICES, default="auto")
    p.add_argument("--tta", choices=TTA, default="none",
                   help="test-time augmentation: none (default, the paper's) or flip (each rotated image also "
                        "upside down, the two maps averaged)")
    p.add_argument("--json", action="store_true", help="print the grasp as JSON")
    p.set_defaults(func=_predict)


_positive, _nonneg = at_least(1), at_least(0)


def _minutes(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of minutes") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text} must be 0 (off) or a positive number of minutes")
    return value


def _train(args) -> int:
    from dataclasses import fields

    from mgmodel.pretrained import resolve_checkpoint
    from mgmodel.trainer import TrainConfig, TrainingInterrupted, resume_command, train

    if args.init:
        args.init = str(resolve_checkpoint(args.init, arch=args.arch or "metagrasp", flag="--init"))

    same = {f.name for f in fields(TrainConfig)} - {"out", "data", "progress"}  # argparse dest = field name
    cfg = TrainConfig(out=args.out, data=tuple(args.data) if args.data else None,
                      progress=False if args.no_progress else None, **{name: getattr(args, name) for name in same})
    try:
        result = train(cfg)
    except TrainingInterrupted as e:  # main() prints "interrupted" and this
        args.interrupted_hint = f" at step {e.step}; {e.checkpoint} saved, continue with `{resume_command(args.out)}`"
        raise
    except KeyboardInterrupt:
        if os.path.exists(os.path.join(args.out, "last.pt")):
            args.interrupted_hint = f"; continue from the run's last checkpoint with `{resume_command(args.out)}`"
        raise
    m = result["metrics"] or {}
    if m and os.environ.get("RANK", "0") == "0":  # under torchrun the summary is rank 0's alone
        rot = next((k for k in m if k.startswith("rot_precision_r")), None)
        print(f"step {result['step']}: val_loss {m['val_loss']:.4f}, grasp-point precision "
              f"{m['grasp_point_precision']:.3f} (aligned), {m.get(rot, float('nan')):.3f} "
              f"(16 rotations, {rot and rot[len('rot_precision_r'):]} px, {m.get('rot_samples', 0)} samples); "
              f"run in {args.out}")
        if m.get("val_positives") and m.get("acc_graspable") == 0:  # seen: a 20,000-episode run stuck like this
            print(f"metagrasp train: warning: at step {result['step']} the network calls none of the held-out "
                  "graspable pixels graspable (acc_graspable 0): it has not learned the graspable class, and its "
                  "grasps will be poor; train longer, or again with another --seed", file=sys.stderr)
    return 0


def _predict(args) -> int:
    from mgmodel.predict import predict_file
    from mgmodel.pretrained import resolve_checkpoint

    result = predict_file(args.image, resolve_checkpoint(args.checkpoint), args.out, grid=args.grid,
                          size_mismatch=args.size_mismatch,
                          device=args.device, force=args.force, tta=args.tta, depth=args.depth)
    if args.json:
        import json

        print(json.dumps(result))
    else:
        print(f"u {result['u']} v {result['v']} angle_index {result['angle_index']} "
              f"angle_deg {result['angle_deg']:.1f} score {result['score']:.4f}")
    print(f"maps: {args.out}", file=sys.stderr)
    return 0
