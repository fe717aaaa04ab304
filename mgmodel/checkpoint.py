"""Training checkpoints: one ``torch.save`` dict that is enough to rebuild the model and to resume.

Contents (:func:`make_checkpoint`): the format name and ``MAJOR.MINOR`` version, the model's
:class:`~mgmodel.nets.ModelConfig` as a plain dict (so the network is rebuilt without knowing the
preset table of the day), the model, optimizer, LR-scheduler and AMP-scaler states, the progress
counters (``step``, ``epoch``, ``batch_in_epoch``), every RNG state the loop draws from, the
training configuration, the data it was trained on (shard paths and their dataset schema
version) and the code version (``mgdata.__version__`` plus ``git describe`` where available).
An exported ensemble (format 1.1, :mod:`mgmodel.pretrained`) adds ``ensemble``: the weights of
its further members, trained with other seeds; ``model_state`` stays the first member, so a
1.0 reader still loads one working network from it.

Only plain containers, numbers, strings and tensors go in, so :func:`load_checkpoint` can use
``torch.load(weights_only=True)``: opening a checkpoint never runs code from the file. A newer
major format is refused (its layout is unknown); a newer minor one loads, as minors only add keys.
Before that, every member of the archive is read against its CRC-32 (:mod:`mgdata.files.archive`): torch
itself never compares them, so a flipped byte in the weights would load as a wrong number.
Writes go to a temporary file that is renamed into place (:mod:`mgdata.files.atomic`), so a killed run
keeps its previous checkpoint intact.
"""

from __future__ import annotations

import os
import random
import re
import subprocess
import textwrap
import zipfile
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from mgdata import __version__ as MGDATA_VERSION
from mgdata.files.archive import check_archive
from mgdata.files.atomic import atomic_path
from mgdata.errors import DataError

from mgmodel.nets import Ensemble, ModelConfig

FORMAT = "metagrasp.checkpoint"
FORMAT_VERSION = "1.1"


@lru_cache(maxsize=1)
def code_version() -> dict:
    """``{"mgdata": "0.1.0", "git": "v0.1-3-gabc1234-dirty" or None}``: what produced a checkpoint."""
    git = None
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], capture_output=True, text=True,
                             timeout=5, cwd=Path(__file__).resolve().parent)
        if out.returncode == 0 and out.stdout.strip():
            git = out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return {"mgdata": MGDATA_VERSION, "git": git}


def rng_state() -> dict:
    """Every global RNG the loop may draw from (input noise, augmentation, workers' seeds)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "gauss": float(gauss)}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(_tuples(state["python"]))
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _tuples(x):
    """random.setstate wants the nested tuples that a save/load may have turned into lists."""
    return tuple(_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


def make_checkpoint(*, model_config: ModelConfig, model_state: dict, optimizer_state: dict, scheduler_state: dict,
                    scaler_state: dict | None, step: int, epoch: int, batch_in_epoch: int, train_config: dict,
                    data: dict, best: dict | None, metrics: dict | None) -> dict:
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "code": code_version(),
        "model_config": model_config.to_dict(), "model_state": model_state,
        "optimizer_state": optimizer_state, "scheduler_state": scheduler_state, "scaler_state": scaler_state,
        "step": int(step), "epoch": int(epoch), "batch_in_epoch": int(batch_in_epoch), "rng": rng_state(),
        "train_config": train_config, "data": data, "best": best, "metrics": metrics,
    }


def save_checkpoint(path: str | os.PathLike, checkpoint: dict) -> Path:
    """Write atomically (:func:`mgdata.files.atomic.atomic_path`): a killed run keeps its previous checkpoint."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(checkpoint, tmp)
    return path


def _major(version: str) -> int:
    try:
        return int(str(version).split(".")[0])
    except ValueError:
        raise DataError(f"checkpoint: format version {version!r} is not MAJOR.MINOR") from None


def _summary(e: Exception, width: int = 300) -> str:
    """A library's message on one line, without terminal colours, shortened at a word (torch's run to
    several lines and a thousand characters; the first line alone often says only that something failed)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(e))
    return textwrap.shorten(text, width, placeholder=" …") or type(e).__name__


def load_checkpoint(path: str | os.PathLike, *, arch: str | None = None, preset: str | None = None,
                    map_location: str | torch.device = "cpu") -> dict:
    """Read and check a checkpoint; refuse a newer major format, or another arch/preset than asked.

    ``path`` is a file: the word ``pretrained`` is resolved where flags become a config
    (:func:`mgmodel.pretrained.resolve_checkpoint`)."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{path}: is a folder; pass a checkpoint file (RUN/last.pt or RUN/best.pt)")
    if not path.exists():
        raise DataError(f"{path}: no such checkpoint")
    if not zipfile.is_zipfile(path):
        raise DataError(f"{path}: not a checkpoint (torch.save writes a zip archive; this file is not one)")
    check_archive(path)  # torch never compares the members' CRCs: a flipped byte would load as a wrong weight
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises anything from pickle, zip and its own unpickler here
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        if found:
            raise DataError(f"{path}: not a metagrasp checkpoint: it holds a pickled {found[1]}, which is never "
                            f"loaded (only tensors and plain containers are: unpickling objects could run code)") \
                from None
        raise DataError(f"{path}: not a readable checkpoint ({type(e).__name__}: {_summary(e)})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise DataError(f"{path}: not a metagrasp checkpoint (no format {FORMAT!r})")
    version = ckpt.get("format_version", "")
    if _major(version) > _major(FORMAT_VERSION):
        raise DataError(f"{path}: checkpoint format {version} is newer than this code reads "
                        f"({FORMAT_VERSION}); upgrade metagrasp")
    try:
        cfg = ModelConfig.from_dict(ckpt["model_config"])
    except (KeyError, TypeError) as e:
        raise DataError(f"{path}: checkpoint has no valid model_config ({e})") from None
    if arch is not None and cfg.arch != arch:
        raise DataError(f"{path}: checkpoint is arch {cfg.arch!r}, asked for {arch!r}; "
                        f"pass --arch {cfg.arch} or train a new run")
    if preset is not None and cfg.preset != preset:
        raise DataError(f"{path}: checkpoint is preset {cfg.preset!r}, asked for {preset!r}; "
                        f"pass --preset {cfg.preset} or train a new run")
    ckpt["model_config"] = cfg
    return ckpt


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict]:
    """The trained network of a checkpoint (an :class:`~mgmodel.nets.Ensemble` where it holds
    several), in eval mode on ``device``, and the checkpoint itself."""
    ckpt = load_checkpoint(path, map_location=device)
    if "model_state" not in ckpt:
        raise DataError(f"{path}: the checkpoint holds no weights (no model_state)")
    states = [ckpt["model_state"], *ckpt.get("ensemble", [])]
    members = []
    for state in states:
        model = ckpt["model_config"].build()
        try:
            model.load_state_dict(state)
        except (AttributeError, TypeError, RuntimeError) as e:
            raise DataError(f"{path}: the weights do not fit the model config ({_summary(e)})") from None
        members.append(model)
    model = members[0] if len(members) == 1 else Ensemble(members)
    return model.to(device).eval(), ckpt
