"""Training from Zarr shards (DESIGN §6): SGD with exponential decay, checkpoints, exact resume,
held-out-object metrics, CPU or CUDA (mixed precision), one process or torch DDP (torchrun).

A run is one folder ``RUN``: ``last.pt`` (after every evaluation, every ``save_every`` steps and
at the end), ``best.pt`` (the evaluation with the highest aligned grasp-point precision within ``radius``
px, ties broken by the lower validation loss), ``metrics.jsonl`` (one line per step, ``"kind": "train"``,
and one per evaluation, ``"kind": "val"``) and ``curves.png``.

Exact resume. The batches of epoch e are a function of (seed, e, workers) alone
(:class:`mgmodel.loader.GraspDataset` with ``set_epoch``), so a resumed run reads past the
``batch_in_epoch`` batches already done (they are decoded, not trained on: at most one epoch of
reading) and sees the rest in the same order; the model, optimizer, scheduler, scaler and every
RNG (per rank) come back from the checkpoint; data loaders get their own seeded generators, so
neither loading nor evaluation draws from the global RNG. On the CPU, with the same thread
count, S steps straight and S/2 + S/2 resumed give the same losses bit for bit
(``tests/test_train.py``). Lines that a killed run logged after its last checkpoint are dropped
from ``metrics.jsonl`` when it resumes. Resuming with another ``--workers`` is allowed but changes
the order of the remaining batches (a warning says so).

What the evaluation measures, on the held-out objects (``split_by_object``: no object of a
validation sample is in any training sample):

- on the aligned label maps (each validation sample rotated so its grasp closes along +x, the
  way the network is trained, no augmentation): ``val_loss`` (the training loss), per-class
  pixel accuracy (``acc_graspable`` … over labeled pixels), and ``grasp_point_precision``: over
  the positive samples, the fraction whose most graspable pixel lies on the 7-pixel positive
  segment. The angle is implicit here: only the labeled orientation is scored, so this asks
  "is the best pixel at the right angle a right pixel?". ``grasp_point_precision_r{R}`` allows R px;
- the real thing, full 16-rotation inference (:func:`mgmodel.infer.predict`) on the first
  ``predict_episodes`` positive validation samples (unrotated image, as a robot sees it; fixed
  per seed): ``rot_point_r{R}``, the fraction whose chosen (u, v) lies within R px (Euclidean) of
  the labeled positive segment (the 7 grasp centres through the labeled (u, v), orthogonal to the
  closing direction), and ``rot_precision_r{R}``, the fraction where also the chosen angle bin
  k matches the label's bin modulo 8 (k and k+8 are the same parallel-jaw grasp with the fingers
  swapped); ``rot_precision_exact_r{R}`` requires k itself.

DDP: under ``torchrun`` (WORLD_SIZE > 1) every rank iterates the same global batch stream and
keeps the slice ``batch[rank::world]`` of each global batch, so ``batch`` is the global batch,
the run's batches are those of a single process, and each rank's share keeps the 8+8 balance;
gradients are averaged by DDP (batch norm stays per rank on the CPU and is synchronised on
CUDA). Every rank thus decodes the whole global batch: simple and exact, but world× the
decoding; a rank split of GraspDataset's blocks would remove that. Rank 0 alone evaluates and
writes files. The same code runs with the gloo backend on CPU, which is how it is tested.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from mgdata.errors import DataError

from mgmodel.checkpoint import load_checkpoint, make_checkpoint, save_checkpoint, set_rng_state
from mgmodel.loader import TrainingData, open_training_data
from mgmodel.infer import predict
from mgmodel.loss import CLIP, REDUCTIONS, affordance_loss
from mgmodel.metrics import AffordanceMetrics, grasp_point_hits
from mgmodel.nets import ARCHS, PRESETS, ModelConfig

AMP_MODES = ("auto", "off", "bf16", "fp16")
DEVICES = ("auto", "cpu", "cuda")
#: What decides a run's results; on ``resume`` these come from the checkpoint, and a different
#: explicit value is refused.
RUN_FIELDS = ("data", "arch", "preset", "input_noise", "batch", "balanced", "augment", "lr", "momentum", "decay",
              "decay_steps", "reduction", "clip", "val_fraction", "split", "seed", "image_size")
#: How this session runs and reports; on ``resume`` left-out ones come from the checkpoint, given ones win.
SESSION_FIELDS = ("threads", "workers", "device", "amp", "eval_every", "save_every", "predict_episodes", "radius")
_DEFAULTS = dict(arch="metagrasp", preset="small", input_noise=0.0, batch=8, balanced=False, augment="none", lr=1e-3,
                 momentum=0.0, decay=0.77, decay_steps=200_000, reduction="official", clip=True, val_fraction=0.15, split="scene", seed=0,
                 workers=0, device="auto", amp="auto", eval_every=0, save_every=500, predict_episodes=16, radius=3)


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Fields left None take the checkpoint's values (``resume``) or the
    defaults in ``_DEFAULTS``; see :meth:`resolved`. ``eval_every`` 0 = at each epoch's end.
    With neither ``steps`` nor ``epochs`` a new run trains one epoch, a resumed one to its end."""

    out: str
    data: tuple[str, ...] | None = None
    arch: str | None = None
    preset: str | None = None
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
    threads: int | None = None
    workers: int | None = None
    device: str | None = None
    amp: str | None = None
    eval_every: int | None = None
    save_every: int | None = None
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
                theirs = prev.get(name, _DEFAULTS.get(name))  # a field newer than the checkpoint: its default
                theirs = tuple(theirs) if name == "data" and theirs is not None else theirs
                if mine is not None and mine != theirs:
                    flag = "--" + name.replace("_", "-")
                    raise DataError(f"resume: {flag} {_show(mine)} differs from the checkpoint's {_show(theirs)}; "
                                    f"leave it out to continue the run, or train a new --out")
                mine = theirs
            values[name] = _DEFAULTS.get(name) if mine is None else mine
        for name in SESSION_FIELDS:
            mine = getattr(self, name)
            mine = prev.get(name) if mine is None else mine
            values[name] = _DEFAULTS.get(name) if mine is None else mine
        if self.steps is None and self.epochs is None:
            values.update(steps=prev.get("steps"), epochs=prev.get("epochs"))
        cfg = replace(self, **values)
        cfg.check()
        return cfg

    def check(self) -> None:
        checks = [
            (bool(self.data), "data: give at least one shard (--data SHARD...)"),
            (self.arch in ARCHS, f"arch: {self.arch!r} is not one of {', '.join(ARCHS)}"),
            (self.preset in PRESETS, f"preset: {self.preset!r} is not one of {', '.join(PRESETS)}"),
            (0 <= self.input_noise < 1, f"input_noise: {self.input_noise} must be in [0, 1)"),
            (self.epochs is None or self.steps is None, "give --epochs or --steps, not both"),
            (self.epochs is None or self.epochs >= 1, f"epochs: {self.epochs} must be at least 1"),
            (self.steps is None or self.steps >= 1, f"steps: {self.steps} must be at least 1"),
            (self.batch >= 1, f"batch: {self.batch} must be at least 1"),
            (self.augment in ("none", "random", "all"), f"augment: {self.augment!r} is not none, random or all"),
            (not self.balanced or self.batch % 2 == 0, f"batch: {self.batch} must be even with --balanced (half +, half -)"),
            (self.lr > 0 and math.isfinite(self.lr), f"lr: {self.lr} must be a positive number"),
            (0 <= self.momentum < 1, f"momentum: {self.momentum} must be in [0, 1)"),
            (0 < self.decay <= 1, f"decay: {self.decay} must be in (0, 1]"),
            (self.decay_steps >= 1, f"decay_steps: {self.decay_steps} must be at least 1"),
            (self.reduction in REDUCTIONS, f"reduction: {self.reduction!r} is not one of {', '.join(REDUCTIONS)}"),
            (0 < self.val_fraction < 1, f"val_fraction: {self.val_fraction} must be in (0, 1)"),
            (self.split in ("scene", "target"), f"split: {self.split!r} is not scene or target"),
            (self.seed >= 0, f"seed: {self.seed} must be non-negative"),
            (self.image_size is None or 16 <= self.image_size <= 2048, f"image_size: {self.image_size} is outside 16..2048"),
            (self.threads is None or self.threads >= 1, f"threads: {self.threads} must be at least 1"),
            (self.workers >= 0, f"workers: {self.workers} must be 0 or more"),
            (self.device in DEVICES, f"device: {self.device!r} is not one of {', '.join(DEVICES)}"),
            (self.amp in AMP_MODES, f"amp: {self.amp!r} is not one of {', '.join(AMP_MODES)}"),
            (self.eval_every >= 0, f"eval_every: {self.eval_every} must be 0 (each epoch) or more"),
            (self.save_every >= 1, f"save_every: {self.save_every} must be at least 1"),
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


# ---------------------------------------------------------------- processes and devices

@dataclass(frozen=True)
class DistEnv:
    """This process's place in a torchrun job (world 1: a plain single-process run)."""

    world: int = 1
    rank: int = 0
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> "DistEnv":
        try:
            world = int(os.environ.get("WORLD_SIZE", "1"))
            rank = int(os.environ.get("RANK", "0"))
            local = int(os.environ.get("LOCAL_RANK", str(rank)))
        except ValueError:
            raise DataError("WORLD_SIZE, RANK and LOCAL_RANK must be integers (as torchrun sets them)") from None
        if world < 1 or not 0 <= rank < world:
            raise DataError(f"RANK {rank} is outside a WORLD_SIZE of {world}")
        return cls(world, rank, local)

    @property
    def main(self) -> bool:
        return self.rank == 0


def pick_device(name: str, env: DistEnv) -> torch.device:
    """auto: CUDA when present (rank's local GPU under torchrun), else the CPU."""
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise DataError("device: cuda asked for, but torch sees no CUDA device; use --device cpu or auto")
        torch.cuda.set_device(env.local_rank % torch.cuda.device_count())
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def amp_dtype(mode: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype: auto = bf16 where the GPU has it, else fp16; none on the CPU."""
    if mode == "off" or device.type != "cuda":
        if mode in ("bf16", "fp16") and device.type != "cuda":
            raise DataError(f"amp: {mode} needs CUDA here; use --amp auto or off on the CPU")
        return None
    if mode == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.bfloat16 if mode == "bf16" else torch.float16


# ---------------------------------------------------------------- the loop

def _generator(*key: int) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed(int(np.random.SeedSequence(list(key)).generate_state(1, np.uint64)[0] >> 1))
    return g


class Trainer:
    """Holds model, optimizer, scheduler and progress; :meth:`fit` runs to ``steps`` or ``epochs``."""

    def __init__(self, cfg: TrainConfig, data: TrainingData, env: DistEnv | None = None,
                 checkpoint: dict | None = None):
        self.cfg, self.data, self.env = cfg, data, env or DistEnv()
        self.device = pick_device(cfg.device, self.env)
        self.amp = amp_dtype(cfg.amp, self.device)
        self.out = Path(cfg.out)
        if cfg.batch % self.env.world:
            raise DataError(f"batch: {cfg.batch} is not divisible by the {self.env.world} processes")
        torch.manual_seed(cfg.seed)
        mcfg = ModelConfig.from_preset(cfg.preset, cfg.arch, input_size=data.image_size, input_noise=cfg.input_noise)
        model = mcfg.build().to(self.device)
        if self.env.world > 1 and self.device.type == "cuda":
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        self.module = model
        self.optimizer = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=cfg.momentum)
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, cfg.decay ** (1 / cfg.decay_steps))
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.amp == torch.float16)
        self.step = self.epoch = self.batch_in_epoch = 0
        self.best: dict | None = None
        self.last_metrics: dict | None = None
        if checkpoint is not None:
            self._restore(checkpoint)
        else:  # the training stream (input noise) is per rank; the initialisation above is shared
            torch.manual_seed(cfg.seed + 1 + self.env.rank)
        if self.env.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)
        else:
            self.model = model
        self.epochs = None if cfg.steps is not None else (cfg.epochs or 1)
        self._log = None

    def finished(self) -> bool:
        return self.step >= self.cfg.steps if self.epochs is None else self.epoch >= self.epochs

    def expected_steps(self) -> int:
        """The run's length in steps: exact with --steps, estimated from the item count with --epochs."""
        if self.epochs is None:
            return self.cfg.steps
        return max(self.step, self.epochs * (self.data.info["train_items"] // self.cfg.batch))

    # -- state

    def _restore(self, ckpt: dict) -> None:
        self.module.load_state_dict(ckpt["model_state"])
        self.optimizer.load_state_dict(ckpt["optimizer_state"])
        self.scheduler.load_state_dict(ckpt["scheduler_state"])
        if ckpt.get("scaler_state") and self.scaler.is_enabled():
            self.scaler.load_state_dict(ckpt["scaler_state"])
        self.step, self.epoch, self.batch_in_epoch = ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]
        self.best, self.last_metrics = ckpt.get("best"), ckpt.get("metrics")
        states = ckpt.get("rng_ranks") or [ckpt["rng"]]
        if len(states) == self.env.world:
            set_rng_state(states[self.env.rank])
        else:  # another world size: per-rank streams cannot continue, start fresh ones per (seed, step)
            torch.manual_seed(self.cfg.seed + 1 + self.env.rank + 7919 * self.step)

    def checkpoint(self) -> dict:
        from mgmodel.checkpoint import rng_state

        mine = rng_state()
        ranks = [mine]
        if self.env.world > 1:
            ranks = [None] * self.env.world
            dist.all_gather_object(ranks, mine)
        ckpt = make_checkpoint(
            model_config=self.module.config, model_state=self.module.state_dict(),
            optimizer_state=self.optimizer.state_dict(), scheduler_state=self.scheduler.state_dict(),
            scaler_state=self.scaler.state_dict() if self.scaler.is_enabled() else None, step=self.step,
            epoch=self.epoch, batch_in_epoch=self.batch_in_epoch, train_config=self.cfg.to_dict(),
            data=self.data.info, best=self.best, metrics=self.last_metrics)
        ckpt["rng_ranks"] = ranks
        return ckpt

    def save(self, best: bool = False) -> None:
        """All ranks call this (the RNG states are gathered); rank 0 writes."""
        ckpt = self.checkpoint()
        if self.env.main:
            save_checkpoint(self.out / "last.pt", ckpt)
            if best:
                save_checkpoint(self.out / "best.pt", ckpt)

    # -- logging

    def _open_log(self) -> None:
        """metrics.jsonl, minus what a killed run logged after the checkpoint being resumed."""
        if not self.env.main:
            return
        path = self.out / "metrics.jsonl"
        kept = []
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line torn by a kill
                if rec.get("step", 0) <= self.step:
                    kept.append(line)
        path.write_text("".join(k + "\n" for k in kept))
        self._log = path.open("a", buffering=1)

    def log(self, record: dict) -> None:
        if self._log is not None:
            self._log.write(json.dumps(record) + "\n")

    # -- steps

    def train_step(self, items: dict) -> float:
        if self.env.world > 1:
            items = {k: items[k][self.env.rank::self.env.world] for k in ("image", "cls", "weight")}
        x, target, weight = self.data.batch_to(items, self.device)
        self.model.train()
        with torch.autocast(self.device.type, dtype=self.amp, enabled=self.amp is not None):
            logits = self.model(x)
        # Every rank's share has the same size, so DDP's average of the ranks' mean losses is the global mean.
        loss = run_loss(self.module, logits, target, weight, self.cfg)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        value = loss.detach()
        if self.env.world > 1:
            dist.all_reduce(value)
            value /= self.env.world
        return float(value)

    def _batches(self):
        """This epoch's remaining global batches, after the ``batch_in_epoch`` already trained on."""
        self.data.train.set_epoch(self.epoch)
        loader = DataLoader(self.data.train, batch_size=None, num_workers=self.cfg.workers,
                            pin_memory=self.device.type == "cuda",
                            generator=_generator(self.cfg.seed, self.epoch, self.env.rank))
        for k, items in enumerate(loader):
            if k >= self.batch_in_epoch:
                yield items

    def fit(self) -> dict:
        """Train to the step or epoch count, evaluating each epoch (or every ``eval_every`` steps) and at the end."""
        from tqdm import tqdm

        cfg = self.cfg
        if self.env.main:
            self.out.mkdir(parents=True, exist_ok=True)
        self._open_log()
        show = self.env.main and cfg.progress is not False
        bar = tqdm(total=self.expected_steps(), initial=self.step, desc=f"train {cfg.arch}", unit="step",
                   disable=None if show else True, dynamic_ncols=True, file=sys.stderr)
        last_eval = -1
        tick, done_since = time.perf_counter(), 0
        try:
            while not self.finished():
                trained = 0
                for items in self._batches():
                    loss = self.train_step(items)
                    if not math.isfinite(loss):
                        raise DataError(f"step {self.step + 1}: the loss is {loss}; lower --lr or check the data")
                    self.step += 1
                    self.batch_in_epoch += 1
                    trained += 1
                    done_since += 1
                    rate = done_since * cfg.batch / max(time.perf_counter() - tick, 1e-9)
                    self.log({"kind": "train", "step": self.step, "epoch": self.epoch, "loss": loss,
                              "lr": self.scheduler.get_last_lr()[0], "samples_per_s": round(rate, 2)})
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss:.4f}", epoch=self.epoch, refresh=False)
                    if self.epochs is None and self.finished():
                        break
                    if cfg.eval_every and self.step % cfg.eval_every == 0:
                        self.evaluate_and_save()
                        last_eval, tick, done_since = self.step, time.perf_counter(), 0
                    elif self.step % cfg.save_every == 0:
                        self.save()
                else:  # the epoch's batches are used up
                    if trained == 0 and self.batch_in_epoch == 0:
                        raise DataError("the training data yields no batch; lower --batch or add data")
                    self.epoch += 1
                    self.batch_in_epoch = 0
                    if not cfg.eval_every and not self.finished():
                        self.evaluate_and_save()
                        last_eval, tick, done_since = self.step, time.perf_counter(), 0
            if last_eval != self.step:
                self.evaluate_and_save()
        except KeyboardInterrupt:
            if self.env.world == 1:
                self.save()
            raise
        finally:
            bar.close()
            if self._log is not None:
                self._log.close()
                self._log = None
        return {"step": self.step, "epoch": self.epoch, "metrics": self.last_metrics, "best": self.best}

    def evaluate_and_save(self) -> None:
        metrics = None
        if self.env.main:
            metrics = evaluate(self.module, self.data, self.cfg, self.device, self.amp)
            metrics.update(step=self.step, epoch=self.epoch)
            self.last_metrics = metrics
            self.log({"kind": "val", **metrics})
        key = f"grasp_point_precision_r{self.cfg.radius}"
        better = self.env.main and _better(metrics, self.best, key)
        if better:
            self.best = {"step": metrics["step"], "metric": key, "value": metrics[key], "val_loss": metrics["val_loss"]}
        self.save(best=better)
        if self.env.main:
            write_curves(self.out / "metrics.jsonl", self.out / "curves.png")


def run_loss(model: torch.nn.Module, logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor,
             cfg: TrainConfig) -> torch.Tensor:
    """The model's loss (its class_scale: MAG's background switch) with the run's reduction and clip."""
    return affordance_loss(logits, target, weight, model.config.class_scale, cfg.reduction, CLIP if cfg.clip else None)


def _better(metrics: dict, best: dict | None, key: str) -> bool:
    """Higher grasp-point precision within R px wins (the exact pixel is too noisy a criterion
    for a 1-px-wide segment), ties broken by the lower validation loss."""
    def score(value, val_loss):
        return (value if value == value else -1.0, -val_loss)
    return best is None or score(metrics[key], metrics["val_loss"]) > score(best.get("value", -1.0), best["val_loss"])


# ---------------------------------------------------------------- evaluation

@torch.no_grad()
def evaluate(model: torch.nn.Module, data: TrainingData, cfg: TrainConfig, device: torch.device,
             amp: torch.dtype | None = None) -> dict:
    """Validation loss, per-class accuracy and grasp-point precision (module docstring)."""
    was = model.training
    model.eval()
    meter = AffordanceMetrics()
    hits_r = counted_r = 0
    loss_sum, n = 0.0, 0
    loader = DataLoader(data.val, batch_size=None, num_workers=cfg.workers, generator=_generator(cfg.seed, 1))
    try:
        for items in loader:
            x, target, weight = data.batch_to(items, device)
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                logits = model(x)
            logits = logits.float()
            loss_sum += float(run_loss(model, logits, target, weight, cfg)) * len(x)
            n += len(x)
            meter.update(logits, target)
            h, c = grasp_point_hits(logits, target, cfg.radius)
            hits_r, counted_r = hits_r + h, counted_r + c
        out = {"val_loss": loss_sum / n if n else float("nan"), **meter.compute(),
               f"grasp_point_precision_r{cfg.radius}": hits_r / counted_r if counted_r else float("nan"),
               "val_items": n, "val_positives": counted_r}
        out.update(rotation_check(model, data.predict_samples(cfg.predict_episodes, cfg.seed), cfg.radius))
    finally:
        model.train(was)
    return out


def segment_distance(u: float, v: float, cu: float, cv: float, angle: float, half: int = 3) -> float:
    """Euclidean distance from (u, v) to the labeled segment: the 2·half+1 grasp centres through
    (cu, cv), orthogonal to the closing direction (cos angle, sin angle)."""
    du, dv = -math.sin(angle), math.cos(angle)
    t = max(-half, min(half, (u - cu) * du + (v - cv) * dv))
    return math.hypot(u - (cu + t * du), v - (cv + t * dv))


def grasp_score(u: int, v: int, k: int, sample, radius: int = 3, half: int = 3,
                n_angles: int = 16) -> tuple[bool, bool, bool]:
    """A predicted grasp (u, v, bin k) against a positive sample's label: (within ``radius`` px of
    its segment, and also the same bin modulo n/2, and also the very same bin)."""
    k_true = int(round(sample.angle / (2 * math.pi / n_angles))) % n_angles
    near = segment_distance(u, v, sample.u, sample.v, sample.angle, half) <= radius
    return near, near and (k - k_true) % (n_angles // 2) == 0, near and k == k_true


def rotation_check(model: torch.nn.Module, samples: list, radius: int = 3, half: int = 3,
                   n_angles: int = 16) -> dict:
    """16-rotation inference on positive samples (``TrainingSample``, label 1, unrotated)."""
    scores = np.array([grasp_score(p.u, p.v, p.angle_index, s, radius, half, n_angles)
                       for s in samples
                       for p in [predict(model, s.rgb, n_angles=n_angles, return_maps=False)]], bool).reshape(-1, 3)
    rates = scores.mean(0) if len(scores) else [float("nan")] * 3
    return {f"rot_point_r{radius}": float(rates[0]), f"rot_precision_r{radius}": float(rates[1]),
            f"rot_precision_exact_r{radius}": float(rates[2]), "rot_samples": len(samples)}


# ---------------------------------------------------------------- curves

def write_curves(metrics_path: str | os.PathLike, png_path: str | os.PathLike) -> Path:
    """Loss (per step and smoothed, train and validation), per-class accuracy and grasp-point
    precision (aligned and 16-rotation) against the step, as one PNG."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    train, val = [], []
    for line in Path(metrics_path).read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        (train if rec.get("kind") == "train" else val).append(rec)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    if train:
        s = np.array([r["step"] for r in train])
        y = np.array([r["loss"] for r in train])
        ax.plot(s, y, lw=0.5, alpha=0.35, color="C0", label="train (per step)")
        k = max(1, len(y) // 50)
        if k > 1:
            ax.plot(s[k - 1:], np.convolve(y, np.ones(k) / k, "valid"), color="C0", label=f"train (mean of {k})")
    if val:
        ax.plot([r["step"] for r in val], [r["val_loss"] for r in val], "o-", color="C3", label="validation")
    ax.set(xlabel="step", ylabel="loss", title="loss", yscale="log" if train and min(y) > 0 else "linear")
    ax.legend(fontsize=8)
    steps = [r["step"] for r in val]
    for name, colour in (("graspable", "g"), ("ungraspable", "r"), ("background", "b")):
        axes[1].plot(steps, [r.get(f"acc_{name}") for r in val], "o-", color=colour, label=name)
    axes[1].set(xlabel="step", ylabel="pixel accuracy", title="held-out objects: per-class accuracy", ylim=(-0.02, 1.02))
    axes[1].legend(fontsize=8)
    keys = [k for k in (val[-1] if val else {}) if k.startswith(("grasp_point_precision", "rot_point", "rot_precision"))]
    for key in keys:
        axes[2].plot(steps, [r.get(key) for r in val], "o-", label=key)
    axes[2].set(xlabel="step", ylabel="fraction of positive samples", title="held-out objects: grasp point",
                ylim=(-0.02, 1.02))
    if keys:
        axes[2].legend(fontsize=7)
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    png_path = Path(png_path)
    tmp = png_path.with_name(f".{png_path.stem}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, png_path)
    return png_path


# ---------------------------------------------------------------- entry point

def train(cfg: TrainConfig, data: TrainingData | None = None) -> dict:
    """Run (or resume) a training run; returns the final step, epoch, metrics and best.

    Under torchrun this joins the process group (gloo on the CPU, NCCL on CUDA) and leaves it at
    the end. ``data`` is for tests and notebooks; by default it is opened from ``cfg.data``.
    """
    env = DistEnv.from_env()
    out = Path(cfg.out)
    checkpoint = None
    if cfg.resume:
        last = out / "last.pt"
        if not last.exists():
            raise DataError(f"{out}: no last.pt to resume; train without --resume first")
        checkpoint = load_checkpoint(last, arch=cfg.arch, preset=cfg.preset)
        before = checkpoint["train_config"].get("workers")
        if cfg.workers is not None and cfg.workers != before:
            print(f"metagrasp train: warning: --workers {cfg.workers} differs from the run's {before}: the rest of "
                  f"this epoch comes in another order than an uninterrupted run would give", file=sys.stderr)
        cfg = cfg.resolved(checkpoint["train_config"])
    else:
        if (out / "last.pt").exists():
            raise DataError(f"{out}: already holds a run (last.pt); pass --resume to continue it or choose a new --out")
        if out.exists() and not out.is_dir():
            raise DataError(f"{out}: exists and is not a folder; choose a new --out")
        cfg = cfg.resolved()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    joined = False
    if env.world > 1 and not dist.is_initialized():
        backend = "nccl" if cfg.device != "cpu" and torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
        joined = True
    try:
        data = data or open_training_data(cfg.data, val_fraction=cfg.val_fraction, seed=cfg.seed,
                                          augment=False if cfg.augment == "none" else cfg.augment,
                                          batch=cfg.batch, balanced=cfg.balanced, image_size=cfg.image_size,
                                          split=cfg.split)
        if checkpoint is not None:
            _check_same_data(checkpoint["data"], data.info)
        trainer = Trainer(cfg, data, env, checkpoint)
        result = trainer.fit()
    finally:
        if joined:
            dist.destroy_process_group()
    return result


def _check_same_data(old: dict, new: dict) -> None:
    for key in ("train_objects", "val_objects", "train_items", "val_items"):
        if old.get(key) != new.get(key):
            raise DataError(f"resume: the data's {key.replace('_', ' ')} differ from the checkpoint's "
                            f"(shards changed since?); resume with the same shards or train a new --out")
