"""What a training run is: :class:`TrainConfig`, its defaults and its checks (no torch here).

A run's fields are of two kinds: ``RUN_FIELDS`` decide its results and come back from the
checkpoint on ``resume`` (a different explicit value is refused); ``SESSION_FIELDS`` say how this
session runs and reports (left-out ones come from the checkpoint, given ones win).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, replace

from mgdata.errors import DataError
from mgdata.machine import cpu_count
from mgdata.splits import SPLITS

from mgmodel.choices import AMP_MODES, ARCHS, AUGMENT_CHOICES, DEVICES, INPUTS, PRESETS, REDUCTIONS

__all__ = ["ARCH_DEFAULTS", "DEFAULTS", "MAX_EPOCHS", "MAX_STEPS", "PER_CPU", "RUN_FIELDS", "SESSION_FIELDS",
           "TrainConfig"]

#: What decides a run's results; on ``resume`` these come from the checkpoint, and a different
#: explicit value is refused.
RUN_FIELDS = ("data", "arch", "preset", "input_noise", "batch", "balanced", "augment", "lr", "momentum", "decay",
              "decay_steps", "reduction", "clip", "val_fraction", "split", "seed", "image_size", "crop",
              "init", "input")
#: How this session runs and reports; on ``resume`` left-out ones come from the checkpoint, given ones win.
SESSION_FIELDS = ("threads", "workers", "device", "amp", "eval_every", "save_every", "checkpoint_minutes", "log_every",
                  "predict_episodes", "radius")
DEFAULTS = dict(arch="metagrasp", preset="small", input_noise=0.0, batch=8, balanced=False, augment="none", lr=1e-3,
                momentum=0.0, decay=0.77, decay_steps=200_000, reduction="official", clip=True, val_fraction=0.15,
                split="scene", seed=0, crop=0, init="", workers=0, device="auto", amp="auto", eval_every=0,
                save_every=500, checkpoint_minutes=10.0, log_every=50, predict_episodes=16, radius=3,
                input="rgb")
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


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Fields left None take the checkpoint's values (``resume``) or the
    defaults in ``DEFAULTS``; see :meth:`resolved`. ``eval_every`` 0 = at each epoch's end.
    With neither ``steps`` nor ``epochs`` a new run trains one epoch, a resumed one to its end."""

    out: str
    data: tuple[str, ...] | None = None
    arch: str | None = None
    preset: str | None = None
    input: str | None = None  # what the network sees: "rgb" (the paper's), "rgbd" or "depth" (mgmodel.depth)
    input_noise: float | None = None  # the official release's N(1, σ) input noise, σ = 0.01 there; training only
    epochs: int | None = None
    steps: int | None = None
    batch: int | None = None
    balanced: bool | None = None
    augment: str | None = None  # "none", "random" (one of the 22 variants per sample and epoch) or "all"
    lr: float | None = None
    momentum: float | None = None
    decay: float | None = None
    decay_steps: int | None = None
    reduction: str | None = None
    clip: bool | None = None  # the official probability clip [0.001, 0.999]; its gradient is 0 outside
    val_fraction: float | None = None
    split: str | None = None  # "scene" or "target": what the held-out object split looks at (split_by_object)
    seed: int | None = None
    image_size: int | None = None
    crop: int | None = None  # train on crop² windows holding each grasp (0: whole images); validation sees whole ones
    init: str | None = None  # start from this checkpoint's network weights (fine-tuning; fresh optimizer); "": none
    threads: int | None = None
    workers: int | None = None
    device: str | None = None
    amp: str | None = None
    eval_every: int | None = None
    save_every: int | None = None
    checkpoint_minutes: float | None = None  # also write last.pt when this long has passed since the last one (0: off)
    log_every: int | None = None  # steps between progress lines when the output is not a terminal
    predict_episodes: int | None = None
    radius: int | None = None
    resume: bool = False
    progress: bool | None = None

    def resolved(self, previous: dict | None = None) -> "TrainConfig":
        """Every None filled from ``previous`` (a checkpoint's config) or the defaults; an explicit
        run-defining value that contradicts ``previous`` is refused."""
        prev = previous or {}
        values = {}
        for name in RUN_FIELDS:
            mine = getattr(self, name)
            if name == "data" and mine is not None:
                mine = tuple(os.fspath(p) for p in mine)
            if previous is not None:
                theirs = prev.get(name, DEFAULTS.get(name))  # a field newer than the checkpoint: its default
                theirs = tuple(theirs) if name == "data" and theirs is not None else theirs
                if mine is not None and mine != theirs:
                    flag = "--" + name.replace("_", "-")
                    raise DataError(f"resume: {flag} {_show(mine)} differs from the checkpoint's {_show(theirs)}; "
                                    f"leave it out to continue the run, or train a new --out")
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
        cpus = cpu_count()
        checks = [
            (bool(self.data), "data: give at least one shard (--data SHARD...)"),
            (self.arch in ARCHS, f"arch: {self.arch!r} is not one of {', '.join(ARCHS)}"),
            (self.preset in PRESETS, f"preset: {self.preset!r} is not one of {', '.join(PRESETS)}"),
            (self.input in INPUTS, f"input: {self.input!r} is not one of {', '.join(INPUTS)}"),
            (0 <= self.input_noise < 1, f"input_noise: {self.input_noise} must be in [0, 1)"),
            (self.epochs is None or self.steps is None, "give --epochs or --steps, not both"),
            (self.epochs is None or 1 <= self.epochs <= MAX_EPOCHS,
             f"epochs: {self.epochs} is outside 1..{MAX_EPOCHS}"),
            (self.steps is None or 1 <= self.steps <= MAX_STEPS, f"steps: {self.steps} is outside 1..{MAX_STEPS}"),
            (self.batch >= 1, f"batch: {self.batch} must be at least 1"),
            (self.augment in AUGMENT_CHOICES, f"augment: {self.augment!r} is not one of {', '.join(AUGMENT_CHOICES)}"),
            (not self.balanced or self.batch % 2 == 0,
             f"batch: {self.batch} must be even with --balanced (half +, half -)"),
            (self.lr > 0 and math.isfinite(self.lr), f"lr: {self.lr} must be a positive number"),
            (0 <= self.momentum < 1, f"momentum: {self.momentum} must be in [0, 1)"),
            (0 < self.decay <= 1, f"decay: {self.decay} must be in (0, 1]"),
            (self.decay_steps >= 1, f"decay_steps: {self.decay_steps} must be at least 1"),
            (self.reduction in REDUCTIONS, f"reduction: {self.reduction!r} is not one of {', '.join(REDUCTIONS)}"),
            (0 < self.val_fraction < 1, f"val_fraction: {self.val_fraction} must be in (0, 1)"),
            (self.split in SPLITS, f"split: {self.split!r} is not one of {', '.join(SPLITS)}"),
            (self.seed >= 0, f"seed: {self.seed} must be non-negative"),
            (self.image_size is None or 16 <= self.image_size <= 2048,
             f"image_size: {self.image_size} is outside 16..2048"),
            (self.crop == 0 or 32 <= self.crop <= 2048, f"crop: {self.crop} must be 0 (whole images) or 32..2048 px"),
            (self.threads is None or self.threads >= 1, f"threads: {self.threads} must be at least 1"),
            (self.threads is None or self.threads <= PER_CPU * cpus,
             f"threads: {self.threads} is more than {PER_CPU}x this machine's {cpus} CPUs; use at most "
             f"{PER_CPU * cpus} ({cpus} is usual)"),
            (self.workers >= 0, f"workers: {self.workers} must be 0 or more"),
            (self.workers <= PER_CPU * cpus,
             f"workers: {self.workers} is more than {PER_CPU}x this machine's {cpus} CPUs; use at most "
             f"{PER_CPU * cpus} (1 to {cpus} is usual)"),
            (self.device in DEVICES, f"device: {self.device!r} is not one of {', '.join(DEVICES)}"),
            (self.amp in AMP_MODES, f"amp: {self.amp!r} is not one of {', '.join(AMP_MODES)}"),
            (self.eval_every >= 0, f"eval_every: {self.eval_every} must be 0 (each epoch) or more"),
            (self.save_every >= 1, f"save_every: {self.save_every} must be at least 1"),
            (self.log_every >= 1, f"log_every: {self.log_every} must be at least 1"),
            (0 <= self.checkpoint_minutes < math.inf,
             f"checkpoint_minutes: {self.checkpoint_minutes} must be 0 (off) or a positive number"),
            (self.predict_episodes >= 0, f"predict_episodes: {self.predict_episodes} must be 0 or more"),
            (self.radius >= 0, f"radius: {self.radius} must be 0 or more"),
        ]
        for ok, message in checks:
            if not ok:
                raise DataError(message)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["data"] = list(d["data"]) if d["data"] is not None else None
        return d


def _show(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)
