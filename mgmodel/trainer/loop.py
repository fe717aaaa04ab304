"""The training loop (docs/DESIGN.md §6): SGD with exponential decay, checkpoints, exact resume,
held-out-object metrics, CPU or CUDA (mixed precision), one process or torch DDP (torchrun).

A run is one folder ``RUN``: ``last.pt`` (after every evaluation, every ``save_every`` steps, when
``checkpoint_minutes`` have passed since the last one, on Ctrl-C and at the end), ``best.pt`` (the
evaluation with the highest aligned grasp-point precision within ``radius`` px, ties broken by the
lower validation loss), ``metrics.jsonl`` (one line per step, ``"kind": "train"``, and one per
evaluation, ``"kind": "val"``, whose metrics :mod:`mgmodel.trainer.evaluation` describes) and
``curves.png``.

Exact resume. The batches of epoch e are a function of (seed, e, workers) alone
(:class:`mgmodel.loader.GraspDataset` with ``set_epoch``), so a resumed run reads past the
``batch_in_epoch`` batches already done (they are decoded, not trained on: at most one epoch of
reading) and sees the rest in the same order; the model, optimizer, scheduler, scaler and every
RNG (per rank) come back from the checkpoint; data loaders get their own seeded generators, so
neither loading nor evaluation draws from the global RNG. On the CPU, with the same thread
count, S steps straight and S/2 + S/2 resumed give the same losses bit for bit
(``tests/mgmodel_tests/test_trainer.py``). Lines that a killed run logged after its last checkpoint are dropped
from ``metrics.jsonl`` when it resumes. Resuming with another ``--workers`` is allowed but changes
the order of the remaining batches (a warning says so). Ctrl-C is held back while a step trains
and logs, so the ``last.pt`` it writes (:class:`TrainingInterrupted`) is a step boundary and
resumes exactly too. One process trains in ``RUN`` at a time (:class:`mgdata.files.lock.FolderLock`).

DDP: under ``torchrun`` (WORLD_SIZE > 1) every rank iterates the same global batch stream and
keeps the slice ``batch[rank::world]`` of each global batch, so ``batch`` is the global batch,
the run's batches are those of a single process, and each rank's share keeps the 8+8 balance;
gradients are averaged by DDP (batch norm stays per rank on the CPU and is synchronised on
CUDA). Every rank walks the whole item order (cheap: block reads) but augments and labels only
its own slice (``GraspDataset.share``: most of a sample's cost), so the ranks divide the data
work between them. Rank 0 alone evaluates and writes files. The same code runs with the gloo
backend on CPU, which is how it is tested.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import replace
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from mgdata.files.atomic import write_text
from mgdata.augment import AUGMENTED_KIND, shard_kind
from mgdata.errors import DataError
from mgdata.files.lock import LOCK_FILE, FolderLock
from mgdata.options import CONFIG_FILE, write_config
from mgdata.files.outputs import claim_output
from mgdata.progress import Progress

from mgmodel.checkpoint import load_checkpoint, make_checkpoint, rng_state, save_checkpoint, set_rng_state
from mgmodel.loader import TrainingData, open_training_data, resolve_shards
from mgmodel.nets import ModelConfig
from mgmodel.trainer.config import TrainConfig
from mgmodel.trainer.curves import write_curves
from mgmodel.trainer.distributed import (DistEnv, agree, amp_dtype, average, gather, pick_device, process_group,
                                         seeded_generator)
from mgmodel.trainer.evaluation import better, evaluate, run_loss
from mgmodel.trainer.resources import check_memory

__all__ = ["Trainer", "TrainingInterrupted", "resume_command", "train"]


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C ended the run after ``checkpoint`` was written at ``step``: ``--resume`` continues it exactly."""

    def __init__(self, checkpoint: Path, step: int):
        super().__init__(f"{checkpoint} saved at step {step}")
        self.checkpoint, self.step = checkpoint, step


def resume_command(out: str | Path) -> str:
    """The command that continues the run in ``out``."""
    return f"metagrasp train --resume --out {shlex.quote(str(out))}"


@contextmanager
def held_interrupt() -> Iterator[None]:
    """Hold Ctrl-C (SIGINT) back until the block ends, then raise it: a step is trained and logged whole.

    Only where Python's own handler is in place and in the main thread (signals go nowhere else).
    """
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    pending = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if pending:
        raise KeyboardInterrupt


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
        if data.input != cfg.input:
            raise DataError(f"input: the run sees {cfg.input!r} but its data was opened for {data.input!r}")
        mcfg = ModelConfig.from_preset(cfg.preset, cfg.arch, input_size=data.image_size, input_noise=cfg.input_noise,
                                       input=cfg.input)
        check_memory(mcfg, data.image_size, cfg.batch, self.device, self.amp, self.env.world)
        torch.manual_seed(cfg.seed)
        model = mcfg.build().to(self.device)
        if cfg.init and checkpoint is None:
            init = load_checkpoint(cfg.init, arch=cfg.arch, preset=cfg.preset, map_location=self.device)
            if init["model_config"].input != cfg.input:
                raise DataError(f"--init {cfg.init}: the network sees input {init['model_config'].input!r}, this "
                                f"run {cfg.input!r}; pass --input {init['model_config'].input} or leave out --init")
            if init.get("ensemble"):
                raise DataError(f"--init {cfg.init}: an ensemble of {1 + len(init['ensemble'])} networks; "
                                "fine-tune one of them (its training run's best.pt) instead")
            model.load_state_dict(init["model_state"])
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
        self._saved_at = time.monotonic()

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
        ranks = gather(rng_state(), self.env)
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
        self._saved_at = time.monotonic()

    def save_due(self) -> bool:
        """Whether ``checkpoint_minutes`` have passed since the last save (all ranks get one answer)."""
        minutes = self.cfg.checkpoint_minutes
        if not minutes:
            return False
        return agree(time.monotonic() - self._saved_at >= 60 * minutes, self.env, self.device)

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
        write_text(path, "".join(k + "\n" for k in kept))
        self._log = path.open("a", buffering=1)

    def log(self, record: dict) -> None:
        if self._log is not None:
            self._log.write(json.dumps(record) + "\n")

    # -- steps

    def train_step(self, items: dict) -> float:
        x, target, weight = self.data.batch_to(items, self.device)
        whole = target.shape[-2] * target.shape[-1]
        if self.cfg.crop:
            x, target, weight = self.data.crop_to(items, x, target, weight, self.cfg.crop)
        self.model.train()
        with torch.autocast(self.device.type, dtype=self.amp, enabled=self.amp is not None):
            logits = self.model(x)
        # Every rank's share has the same size, so DDP's average of the ranks' mean losses is the global mean.
        loss = run_loss(self.module, logits, target, weight, self.cfg)
        if self.cfg.reduction == "official" and target.shape[-2] * target.shape[-1] != whole:
            loss = loss * (target.shape[-2] * target.shape[-1] / whole)  # per-pixel scale of the whole image
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        return float(average(loss.detach(), self.env))

    def _batches(self):
        """This epoch's remaining global batches, after the ``batch_in_epoch`` already trained on."""
        self.data.train.set_epoch(self.epoch)
        if self.env.world > 1:
            self.data.train.share(self.env.rank, self.env.world)  # each rank labels only its slice of a batch
        loader = DataLoader(self.data.train, batch_size=None, num_workers=self.cfg.workers,
                            pin_memory=self.device.type == "cuda",
                            generator=seeded_generator(self.cfg.seed, self.epoch, self.env.rank))
        for k, items in enumerate(loader):
            if k >= self.batch_in_epoch:
                yield items

    def fit(self) -> dict:
        """Train to the step or epoch count, evaluating each epoch (or every ``eval_every`` steps) and at the end."""
        cfg = self.cfg
        if self.env.main:
            self.out.mkdir(parents=True, exist_ok=True)
        self._open_log()
        bar = Progress(self.expected_steps(), f"train {cfg.arch}", "step", initial=self.step,
                       enabled=self.env.main and cfg.progress is not False, every=cfg.log_every, every_s=None)
        last_eval = (self.last_metrics or {}).get("step", -1)  # a resumed finished run is not evaluated again
        tick, done_since = time.perf_counter(), 0
        try:
            while not self.finished():
                trained = 0
                for items in self._batches():
                    with held_interrupt():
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
                    bar.update(1, f"loss {loss:.4f}, {rate:.1f} samples/s, epoch {self.epoch}")
                    if self.epochs is None and self.finished():
                        break
                    if cfg.eval_every and self.step % cfg.eval_every == 0:
                        self.evaluate_and_save()
                        last_eval, tick, done_since = self.step, time.perf_counter(), 0
                    elif self.step % cfg.save_every == 0 or self.save_due():
                        self.save()
                else:  # the epoch's batches are used up
                    if trained == 0 and self.batch_in_epoch == 0:
                        raise DataError("the training data yields no batch; lower --batch or add data")
                    with held_interrupt():
                        self.epoch += 1
                        self.batch_in_epoch = 0
                    if not cfg.eval_every and not self.finished():
                        self.evaluate_and_save()
                        last_eval, tick, done_since = self.step, time.perf_counter(), 0
            if last_eval != self.step:
                self.evaluate_and_save()
            bar.close()
        except KeyboardInterrupt:
            if self.env.world > 1:  # the other ranks may be gone: no collective save
                raise
            self.save()
            raise TrainingInterrupted(self.out / "last.pt", self.step) from None
        finally:
            bar.close(finished=False)
            if self._log is not None:
                self._log.close()
                self._log = None
        return {"step": self.step, "epoch": self.epoch, "metrics": self.last_metrics, "best": self.best}

    def evaluate_and_save(self) -> None:
        """Evaluate (Ctrl-C may end it: the run's state is untouched), then record and save it whole."""
        metrics = None
        if self.env.main:
            metrics = evaluate(self.module, self.data, self.cfg, self.device, self.amp)
            metrics.update(step=self.step, epoch=self.epoch)
        with held_interrupt():
            key = f"grasp_point_precision_r{self.cfg.radius}"
            is_better = self.env.main and better(metrics, self.best, key)
            if self.env.main:
                self.last_metrics = metrics
                self.log({"kind": "val", **metrics})
            if is_better:
                self.best = {"step": metrics["step"], "metric": key, "value": metrics[key],
                             "val_loss": metrics["val_loss"]}
            self.save(best=is_better)
        if self.env.main:
            write_curves(self.out / "metrics.jsonl", self.out / "curves.png")


def train(cfg: TrainConfig, data: TrainingData | None = None) -> dict:
    """Run (or resume) a training run; returns the final step, epoch, metrics and best.

    Under torchrun this joins the process group (gloo on the CPU, NCCL on CUDA) and leaves it at
    the end. ``data`` is for tests and notebooks; by default it is opened from ``cfg.data``.
    The options and ``out`` are checked before any work (a file, a shard being read, a folder
    that cannot be written are refused); ``out`` is held by one process at a time (rank 0 locks
    it). A run that fails before its first checkpoint (a full disk, a damaged shard, a bad option
    found late) leaves nothing it created: its log, curves and lock go, and the folder if it made it.
    """
    env = DistEnv.from_env()
    out = Path(cfg.out)
    if cfg.data:
        cfg = replace(cfg, data=tuple(resolve_shards(cfg.data)))
    if cfg.init:  # recorded as the file it was, and checked before any work ("pretrained": resolved by the CLI)
        cfg = replace(cfg, init=str(Path(cfg.init).resolve()))
        if not Path(cfg.init).is_file():
            raise DataError(f"--init {cfg.init}: no such checkpoint")
        if Path(cfg.init).parent == out.resolve():  # best.pt / last.pt there are rewritten by this run
            raise DataError(f"--init {cfg.init}: lies in --out {out}, whose checkpoints this run rewrites; "
                            "copy it elsewhere or choose another --out")
    if not cfg.resume and cfg.augment is None and cfg.data and all(shard_kind(p) == AUGMENTED_KIND for p in cfg.data):
        cfg = replace(cfg, augment="none")  # augmented already: the default augmentation is theirs
    if not cfg.resume:  # a resumed run's options are checked once the checkpoint has filled them in
        cfg = cfg.resolved()
    claim_output(out, _stores(cfg.data), force=True, folder=True)
    if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
        raise DataError(f"{out}: not writable (read-only file system or no permission); choose another --out")
    made = not out.exists()
    before = {p.name for p in out.iterdir()} if out.is_dir() else set()
    try:
        with FolderLock(out) if env.main else nullcontext():
            try:
                return _train(cfg, data, env, out)
            except BaseException:
                if env.main:  # still under the lock: no other writer's files are touched
                    _remove_unfinished(out, before)
                raise
    except BaseException:
        if made and env.main and out.is_dir() and {p.name for p in out.iterdir()} <= {LOCK_FILE}:
            (out / LOCK_FILE).unlink(missing_ok=True)
            out.rmdir()
        raise


def _remove_unfinished(out: Path, before: set[str]) -> None:
    """Remove what a run that has no ``last.pt`` (nothing to resume) wrote into ``out``; what was there stays."""
    if (out / "last.pt").exists():
        return
    for path in out.iterdir():
        if path.name in before:
            continue
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)


def _train(cfg: TrainConfig, data: TrainingData | None, env: DistEnv, out: Path) -> dict:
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
        claim_output(out, _stores(cfg.data), force=True, folder=True)  # the checkpoint's shards are inputs too
    else:
        if (out / "last.pt").exists():
            raise DataError(f"{out}: already holds a run (last.pt); pass --resume to continue it or choose a new --out")
    if env.main:  # every resolved option, as --config reads it back
        write_config(out / CONFIG_FILE, cfg.to_dict())
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    with process_group(env, cfg.device):
        data = data or open_training_data(cfg.data, val_fraction=cfg.val_fraction, seed=cfg.seed,
                                          augment=False if cfg.augment == "none" else cfg.augment,
                                          batch=cfg.batch, balanced=cfg.balanced, image_size=cfg.image_size,
                                          split=cfg.split, input=cfg.input)
        if checkpoint is not None:
            _check_same_data(checkpoint["data"], data.info)
        return Trainer(cfg, data, env, checkpoint).fit()


def _stores(paths) -> list[str]:
    """The shards among ``paths`` that a run folder must not be or lie in (a folder that is no Zarr store
    is refused by the reader, with its own message)."""
    return [p for p in paths or () if not Path(p).is_dir() or (Path(p) / "zarr.json").is_file()]


def _check_same_data(old: dict, new: dict) -> None:
    for key in ("train_objects", "val_objects", "train_items", "val_items"):
        if old.get(key) != new.get(key):
            raise DataError(f"resume: the data's {key.replace('_', ' ')} differ from the checkpoint's "
                            f"(shards changed since?); resume with the same shards or train a new --out")
