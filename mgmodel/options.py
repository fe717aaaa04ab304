"""What a training run is: :class:`TrainConfig`, its defaults and its checks (no torch here, so
``metagrasp train --help`` starts without it; :mod:`mgmodel.trainer.config` is its old address).

Each field declares its ``train`` flag, help, bounds and default (:func:`mgdata.options.option`):
the parser, ``--help`` and these checks come from that one declaration. The defaults are the
recipe's measured settings (the small network, 22× augmentation on the fly, 128² windows, SGD
with momentum 0.9 at lr 0.01 and no probability clip): a plain ``metagrasp train`` trains as the
recipe does; the paper's own optimizer (lr 1e-3, plain SGD, the clip) stalls at 224².

A run's fields are of two kinds: ``RUN_FIELDS`` decide its results and come back from the
checkpoint on ``resume`` (a different explicit value is refused); ``SESSION_FIELDS`` say how this
session runs and reports (left-out ones come from the checkpoint, given ones win). A checkpoint
that lacks a field was trained before it existed, with its value then: ``UNRECORDED``.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, replace

from mgdata.errors import DataError
from mgdata.machine import cpu_count
from mgdata.options import IMAGE_SIZES, fallbacks, flag_of, option, problems
from mgdata.datasets.splits import SPLITS

from mgmodel.choices import AMP_MODES, ARCHS, AUGMENT_CHOICES, DEVICES, INPUTS, PRESETS, REDUCTIONS, SIZE_MISMATCH, TTA

__all__ = ["ARCH_DEFAULTS", "CROP", "DEFAULTS", "MAX_EPOCHS", "MAX_STEPS", "PER_CPU", "RUN_FIELDS", "SESSION_FIELDS",
           "UNRECORDED", "PredictOptions", "TrainConfig"]

#: What decides a run's results; on ``resume`` these come from the checkpoint, and a different
#: explicit value is refused.
RUN_FIELDS = ("data", "arch", "preset", "input_noise", "batch", "balanced", "augment", "lr", "momentum", "decay",
              "decay_steps", "reduction", "clip", "val_fraction", "split", "seed", "image_size", "crop",
              "init", "input")
#: How this session runs and reports; on ``resume`` left-out ones come from the checkpoint, given ones win.
SESSION_FIELDS = ("threads", "workers", "device", "amp", "eval_every", "save_every", "checkpoint_minutes", "log_every",
                  "predict_episodes", "radius")
#: Defaults that differ by arch. MAG's loss is normalised as Zeng et al.'s trainer normalises it (the
#: arc-robot-vision release: a class-weighted cross-entropy averaged over the summed weight of the
#: labeled pixels). "official" (sum / B·H·W·3) divides mag-bg's loss by 27× more on 224² images
#: (mag's by 179×), and at the same lr and steps mag-bg grasped household objects at 25.0 % under
#: it against 68.8 % under "weight" (random 28.1 %; tools/mag_diagnose.py, README).
ARCH_DEFAULTS = {"mag": dict(reduction="weight"), "mag-bg": dict(reduction="weight")}
#: Per CPU, the most ``workers`` or ``threads`` a run may ask for: past it, processes or threads only
#: contend (and thousands of workers exhaust the machine), so a larger count is taken for a typo.
PER_CPU = 4
#: ``steps`` and ``epochs`` past these are typos rather than runs (a billion steps is years here).
MAX_STEPS, MAX_EPOCHS = 10**9, 10**6
#: The recipe's window side (``--crop``): 2.7x the samples/s of whole 224² images.
CROP = 128
#: What a run whose checkpoint lacks a field trained with: the field's default when it was added, which
#: was the default until the defaults became the recipe's. A field added later goes here with its
#: value before it existed.
UNRECORDED = dict(arch="metagrasp", preset="small", input_noise=0.0, batch=8, balanced=False, augment="none",
                  lr=1e-3, momentum=0.0, decay=0.77, decay_steps=200_000, reduction="official", clip=True,
                  val_fraction=0.15, split="scene", seed=0, crop=0, init="", input="rgb")


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Fields left None take the checkpoint's values (``resume``) or the
    defaults (``DEFAULTS``, from the declarations); see :meth:`resolved`. With neither ``steps``
    nor ``epochs`` a new run trains one epoch, a resumed one to its end."""

    out: str
    data: tuple[str, ...] | None = option(
        nargs="+", metavar="SHARD",
        help="Zarr shard(s): episode or augmented (path or URL), or a collection folder (collect.json beside "
             "shard-*.zarr), which stands for its shards")
    arch: str | None = option(choices=ARCHS, fallback="metagrasp", help="network")
    preset: str | None = option(choices=PRESETS, fallback="small", help="network size (full = ResNet-50)")
    input: str | None = option(
        choices=INPUTS, fallback="rgb",
        help="what the network sees: rgb (the paper's), rgbd (colour and depth) or depth; depth enters as height "
             "above the table with the sensor's holes filled (mgmodel.depth), and needs shards that carry depth")
    input_noise: float | None = option(
        metavar="SIGMA", fallback=0.0,
        help="multiply the normalised input by N(1, SIGMA) in training (official 0.01); in [0, 1)")
    epochs: int | None = option(low=1, high=MAX_EPOCHS, default_text="1; resumed: to the run's end",
                                help="passes over the training items")
    steps: int | None = option(low=1, high=MAX_STEPS, help="optimizer steps in total (counting resumed ones)")
    batch: int | None = option(
        low=1, fallback=8,
        help="global batch size. Checked against the memory of the device before the run: refused when what the "
             "backward pass must keep exceeds it, warned when twice that exceeds what is free now")
    balanced: bool | None = option(action="store_true", fallback=False,
                                   help="each batch half positives, half negatives (official: --batch 16 --balanced)")
    augment: str | None = option(
        choices=AUGMENT_CHOICES, nargs="?", const="random", fallback="random",
        default_text="random; none for augmented shards",
        help="22x augmentation of episode shards on the fly (flip x -5..+5 deg): 'random' (also when given bare) "
             "one variant per sample and epoch, 'all' every variant (22x longer epochs), 'flip' the flip-only "
             "ablation: each sample as it is or flipped upside down, no rotation; 'none' the samples as recorded")
    lr: float | None = option(fallback=0.01,
                              help="learning rate, decayed by --decay every --decay-steps (applied per step)")
    momentum: float | None = option(fallback=0.9, help="SGD momentum (0: plain SGD, as the official release)")
    decay: float | None = option(fallback=0.77, help="lr decay factor, in (0, 1]")
    decay_steps: int | None = option(low=1, fallback=200_000, default_text="200000, official",
                                     help="steps per --decay factor")
    reduction: str | None = option(
        choices=REDUCTIONS, fallback="official",
        default_text="official: sum / (B*H*W*3); for mag and mag-bg weight: over the summed label weight",
        help="loss normalisation")
    clip: bool | None = option(
        action="both", fallback=False,
        help="the official probability clip [0.001, 0.999] in the loss, which gives a pixel past it no gradient: "
             "a segment pixel the background has swamped never recovers")
    val_fraction: float | None = option(fallback=0.15, help="share of samples whose objects are held out, in (0, 1)")
    split: str | None = option(
        choices=SPLITS, fallback="scene",
        help="held-out objects: scene keeps every object of a scene on one side; target holds out grasped objects "
             "only, for pile data whose scenes chain all objects together")
    seed: int | None = option(low=0, fallback=0, help="initialisation, split and batch order")
    image_size: int | None = option(
        low=IMAGE_SIZES[0], high=IMAGE_SIZES[1], metavar="PX", default_text="the shards' size; smaller is refused",
        help="pad the images (table grey, background) to this square, as the official release pads 200² to 288²")
    crop: int | None = option(
        low=32, high=IMAGE_SIZES[1], off=0, fallback=CROP, metavar="PX", units="px",
        help="train on PX x PX windows, each holding its grasp at a random place at least PX/4 from the window's "
             "edges (the network is fully convolutional: validation and inference see whole images); fewer pixels "
             "a step, more samples a second; 0: whole images")
    init: str | None = option(
        fallback="", metavar="CKPT", default_text="a fresh initialisation",
        help="start from the network weights of checkpoint CKPT ('pretrained': the shipped network of --arch) of "
             "the same --arch and --preset, with a fresh optimizer and schedule: fine-tuning, e.g. on added "
             "on-policy data")
    threads: int | None = option(low=1, default_text="torch's; more than 4 per CPU is refused",
                                 help="torch CPU threads")
    workers: int | None = option(low=0, fallback=0,
                                 help="data loader processes (0: in the main process; more than 4 per CPU is "
                                      "refused)")
    device: str | None = option(choices=DEVICES, fallback="auto", help="auto: CUDA if present")
    amp: str | None = option(choices=AMP_MODES, fallback="auto",
                             help="mixed precision on CUDA (auto: bf16 where supported, else fp16 with loss scaling)")
    eval_every: int | None = option(low=1, off=0, fallback=0, metavar="STEPS", default_text="each epoch",
                                    help="evaluate every STEPS")
    save_every: int | None = option(low=1, fallback=500, metavar="STEPS", help="write last.pt every STEPS")
    checkpoint_minutes: float | None = option(
        low=0, fallback=10.0, metavar="MIN", units="min",
        help="also write last.pt when MIN minutes have passed since the last one (fractions allowed; 0: off), "
             "so a killed slow run loses at most that much")
    log_every: int | None = option(
        low=1, fallback=50, metavar="STEPS",
        help="when the output is not a terminal (a log file, a pipe), print a progress line every STEPS (a "
             "terminal gets a bar)")
    predict_episodes: int | None = option(
        low=0, fallback=16, metavar="N",
        help="held-out positives checked with full 16-rotation inference at each evaluation")
    radius: int | None = option(low=0, fallback=3, units="px", help="pixel tolerance of the grasp-point checks")
    resume: bool = False
    progress: bool | None = None

    def resolved(self, previous: dict | None = None) -> "TrainConfig":
        """Every None filled from ``previous`` (a checkpoint's config; a field it lacks from
        ``UNRECORDED``) or the defaults; an explicit run-defining value that contradicts
        ``previous`` is refused."""
        prev = previous or {}
        values = {}
        for name in RUN_FIELDS:
            mine = getattr(self, name)
            if name == "data" and mine is not None:
                mine = tuple(os.fspath(p) for p in mine)
            if previous is not None:
                theirs = prev.get(name, UNRECORDED.get(name, DEFAULTS.get(name)))  # older than the field: then
                theirs = tuple(theirs) if name == "data" and theirs is not None else theirs
                if mine is not None and mine != theirs:
                    raise DataError(f"resume: {flag_of(name)} {_show(mine)} differs from the checkpoint's "
                                    f"{_show(theirs)}; leave it out to continue the run, or train a new --out")
                mine = theirs
            default = ARCH_DEFAULTS.get(values.get("arch"), {}).get(name, DEFAULTS.get(name))
            values[name] = default if mine is None else mine
        for name in SESSION_FIELDS:
            mine = getattr(self, name)
            mine = prev.get(name) if mine is None else mine
            values[name] = DEFAULTS.get(name) if mine is None else mine
        if self.steps is None and self.epochs is None:
            values.update(steps=prev.get("steps"), epochs=prev.get("epochs"))
        cfg = replace(self, **values)
        cfg.check()
        return cfg

    def check(self) -> None:
        """The declared bounds and choices (:func:`mgdata.options.problems`), then what ties fields together."""
        for name, problem in problems(self):
            raise DataError(f"{flag_of(name)}: {problem}")
        cpus = cpu_count()
        checks = [
            (bool(self.data), "--data: give at least one shard (--data SHARD...)"),
            (0 <= self.input_noise < 1, f"--input-noise: {self.input_noise} must be in [0, 1)"),
            (self.epochs is None or self.steps is None, "give --epochs or --steps, not both"),
            (not self.balanced or self.batch % 2 == 0,
             f"--batch: {self.batch} must be even with --balanced (half +, half -)"),
            (self.lr > 0 and math.isfinite(self.lr), f"--lr: {self.lr} must be a positive number"),
            (0 <= self.momentum < 1, f"--momentum: {self.momentum} must be in [0, 1)"),
            (0 < self.decay <= 1, f"--decay: {self.decay} must be in (0, 1]"),
            (0 < self.val_fraction < 1, f"--val-fraction: {self.val_fraction} must be in (0, 1)"),
            (self.threads is None or self.threads <= PER_CPU * cpus,
             f"--threads: {self.threads} is more than {PER_CPU}x this machine's {cpus} CPUs; use at most "
             f"{PER_CPU * cpus} ({cpus} is usual)"),
            (self.workers <= PER_CPU * cpus,
             f"--workers: {self.workers} is more than {PER_CPU}x this machine's {cpus} CPUs; use at most "
             f"{PER_CPU * cpus} (1 to {cpus} is usual)"),
        ]
        for ok, message in checks:
            if not ok:
                raise DataError(message)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["data"] = list(d["data"]) if d["data"] is not None else None
        return d


@dataclass(frozen=True)
class PredictOptions:
    """How ``metagrasp predict`` runs the network on its image (the image and the output are its
    arguments); each field declares its flag."""

    checkpoint: str = option("", metavar="CKPT", help="RUN/best.pt or RUN/last.pt, or 'pretrained' (the shipped "
                                                      "network)")
    grid: bool = option(False, action="store_true", help="write the 16 orientations as a grid")
    depth: str = option(
        "", metavar="FILE",
        help="the depth image of IMAGE, for a checkpoint trained with --input rgbd or depth: .npy of float metres "
             "or a 16-bit PNG of millimetres, 0 where the sensor gave no reading (refused for an rgb checkpoint, "
             "which would ignore it)")
    size_mismatch: str = option("refuse", choices=SIZE_MISMATCH,
                                help="image not at the trained size: refuse, resize to it, or run at native size")
    device: str = option("auto", choices=DEVICES, help="auto: CUDA if present")
    tta: str = option("none", choices=TTA,
                      help="test-time augmentation: none (the paper's) or flip (each rotated image also upside "
                           "down, the two maps averaged)")

    def __post_init__(self):
        for name, problem in problems(self):
            raise DataError(f"{flag_of(name)}: {problem}")


#: Each field's value when neither the command line nor a checkpoint gives one (MAG's: ``ARCH_DEFAULTS``).
DEFAULTS = {k: v for k, v in fallbacks(TrainConfig).items() if v is not None}


def _show(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)
