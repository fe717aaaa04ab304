"""The verbs mgmodel owns: train, predict; parsing and printing only. Handlers import torch lazily
(``metagrasp --help`` stays fast), the work is :mod:`mgmodel.trainer` and :mod:`mgmodel.predict`."""

from __future__ import annotations

import argparse
import os
import sys

from mgdata.cliargs import one_line_errors
from mgdata.options import add_config_flag, add_options, given, read_config

from mgmodel.options import PredictOptions, TrainConfig


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train the affordance network (or MAG) from Zarr shards",
        description="Train from episode shards (with the 22x augmentation on the fly) or materialized augmented "
                    "shards. The defaults are the recipe's measured settings: the small network on 128² windows "
                    "around each grasp, SGD with momentum 0.9 at lr 0.01 decayed by --decay every --decay-steps "
                    "(applied per step), no probability clip, batch 8 (the paper's optimizer: --lr 0.001 "
                    "--momentum 0 --clip, which stalls at 224²); validation on held-out objects every epoch (or "
                    "--eval-every steps). Writes RUN/last.pt, RUN/best.pt, RUN/metrics.jsonl, RUN/curves.png and "
                    "RUN/config.json (every resolved option; --config reads it back). Under torchrun it trains "
                    "with DDP (--batch is the global batch). With --resume the run continues exactly where "
                    "RUN/last.pt left it: options left out come from the checkpoint, and options that define the "
                    "run (data, network, optimizer, batch, split, seed) cannot change. Ctrl-C writes RUN/last.pt "
                    "at the step boundary and names the --resume command; one process trains in RUN at a time.")
    add_options(p, TrainConfig, only=("data",))
    p.add_argument("--out", required=True, metavar="RUN",
                   help="run folder (created; must not hold a run unless --resume, never a file or a shard "
                        "being read)")
    length = p.add_mutually_exclusive_group()
    add_options(length, TrainConfig, only=("epochs", "steps"))
    add_options(p, TrainConfig, skip=("data", "epochs", "steps"))
    add_config_flag(p, "a run's RUN/config.json, or any of its keys")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN from RUN/last.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or lines")
    p.set_defaults(func=_train)
    one_line_errors(p)

    p = sub.add_parser(
        "predict", help="affordance maps and the best grasp for one image",
        description="Run 16-rotation inference with a trained checkpoint on an RGB image (PNG/JPEG) and write the "
                    "affordance maps of the chosen orientation in the paper's colours (green graspable, red "
                    "ungraspable, blue background) with the grasp drawn; --grid writes all 16 orientations. Prints "
                    "u v angle_index angle_deg score. The image must have the size the network was trained at, "
                    "unless --size-mismatch says to resize it (the grasp is mapped back to the original pixels) or "
                    "to run at its own size (the network is fully convolutional; right only at the same mm/px).")
    p.add_argument("image", metavar="IMAGE", help="RGB image file (PNG or JPEG)")
    add_options(p, PredictOptions, only=("checkpoint",), required=("checkpoint",))
    p.add_argument("--out", required=True, metavar="MAPS.png",
                   help="output picture (.png or .jpg, in an existing folder; never the input image; an existing "
                        "file only with --force; written to a temporary name and renamed)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    add_options(p, PredictOptions, skip=("checkpoint",))
    p.add_argument("--json", action="store_true", help="print the grasp as JSON")
    p.set_defaults(func=_predict)
    one_line_errors(p)


def _train(args) -> int:
    from mgmodel.pretrained import resolve_checkpoint
    from mgmodel.trainer import TrainingInterrupted, resume_command, train

    values = read_config(args.config, TrainConfig) if args.config else {}
    for name in ("out", "resume", "progress"):  # where and how this command runs, never the file's
        values.pop(name, None)
    values.update(given(args, TrainConfig))
    if values.get("init"):
        values["init"] = str(resolve_checkpoint(values["init"], arch=values.get("arch") or "metagrasp", flag="--init"))
    cfg = TrainConfig(out=args.out, resume=args.resume, progress=False if args.no_progress else None, **values)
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

    opts = PredictOptions(**given(args, PredictOptions))
    result = predict_file(args.image, resolve_checkpoint(opts.checkpoint), args.out, grid=opts.grid,
                          size_mismatch=opts.size_mismatch, device=opts.device, force=args.force, tta=opts.tta,
                          depth=opts.depth or None)
    if args.json:
        import json

        print(json.dumps(result))
    else:
        print(f"u {result['u']} v {result['v']} angle_index {result['angle_index']} "
              f"angle_deg {result['angle_deg']:.1f} score {result['score']:.4f}")
    print(f"maps: {args.out}", file=sys.stderr)
    return 0
