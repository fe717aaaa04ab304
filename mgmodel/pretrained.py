"""The shipped network: ``--checkpoint pretrained`` anywhere a checkpoint is read, and the export
that makes one from a training run.

A shipped file is a checkpoint (:mod:`mgmodel.checkpoint`) reduced to what inference needs —
model config, weights, the data record (trained image size, held-out objects), training
configuration, metrics and code version — plus ``provenance``: the command that produced it,
its data seed and the commit. Optimizer, scheduler and RNG states are dropped (a shipped network
is not resumed), which makes it a third of the size of ``last.pt``. An export with ``members``
is an ensemble (:class:`mgmodel.nets.Ensemble`): the further members' weights go in ``ensemble``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from mgdata.errors import DataError

from mgmodel.checkpoint import FORMAT, FORMAT_VERSION, code_version, load_checkpoint, save_checkpoint

__all__ = ["PRETRAINED", "REQUIRED_PROVENANCE", "SHIPPED", "current_commit", "export_weights", "pretrained_path",
           "provenance", "resolve", "resolve_checkpoint"]

PRETRAINED = "pretrained"  # the --checkpoint word for the shipped network
REQUIRED_PROVENANCE = ("command", "data_seed", "commit", "software_version", "created")
#: The shipped network of each arch, a file under ``mgmodel/weights/`` (an install may lack one).
SHIPPED = {"metagrasp": "metagrasp.pt", "mag-bg": "mag-bg.pt"}
_WEIGHTS = Path(__file__).resolve().parent / "weights"
_KEEP = ("format", "format_version", "code", "model_config", "model_state", "step", "epoch", "train_config",
         "data", "best", "metrics", "ensemble")


def pretrained_path(arch: str = "metagrasp") -> Path:
    """Where the shipped network of ``arch`` lives (package data); ``METAGRASP_PRETRAINED`` points
    the metagrasp one elsewhere."""
    if arch not in SHIPPED:
        raise DataError(f"pretrained: no network of arch {arch!r} is ever shipped (only {', '.join(SHIPPED)})")
    if arch == "metagrasp" and os.environ.get("METAGRASP_PRETRAINED"):
        return Path(os.environ["METAGRASP_PRETRAINED"])
    return _WEIGHTS / SHIPPED[arch]


def resolve_checkpoint(checkpoint: str | os.PathLike, arch: str = "metagrasp", flag: str = "--checkpoint") -> Path:
    """The file ``checkpoint`` names: the shipped network of ``arch`` for ``pretrained``, else the path
    itself. The one place the word is read: every verb calls it where its flags become a config."""
    if os.fspath(checkpoint) != PRETRAINED:
        return Path(checkpoint)
    path = pretrained_path(arch)
    if not path.is_file():
        raise DataError(f"{flag} pretrained: this installation ships no {arch} network ({path} is missing); "
                        "train one with `metagrasp recipe` or pass a checkpoint file")
    return path


resolve = resolve_checkpoint  # the name callers outside mgmodel have used


def export_weights(src: str | os.PathLike, dest: str | os.PathLike, provenance: dict,
                   members: Sequence[str | os.PathLike] = ()) -> Path:
    """Write the inference part of checkpoint ``src`` with ``provenance`` to ``dest`` (atomically);
    ``members``, checkpoints of the same model config, make it an ensemble with ``src`` first."""
    missing = [k for k in REQUIRED_PROVENANCE if provenance.get(k) in (None, "")]
    if missing:
        raise DataError(f"export: provenance lacks {', '.join(missing)}")
    ckpt = load_checkpoint(src)
    out = {k: ckpt[k] for k in _KEEP if k in ckpt}
    for member in members:
        other = load_checkpoint(member)
        if other["model_config"] != ckpt["model_config"]:
            raise DataError(f"export: {member} is another model config than {src}; an ensemble's members share one")
        out["ensemble"] = [*out.get("ensemble", []), other["model_state"], *other.get("ensemble", [])]
    out["model_config"] = ckpt["model_config"].to_dict()
    out["format_version"] = FORMAT_VERSION
    out["provenance"] = dict(provenance)
    return save_checkpoint(dest, out)


def provenance(path: str | os.PathLike = PRETRAINED) -> dict:
    """The provenance record of a shipped (or exported) network; a training checkpoint has none."""
    ckpt = load_checkpoint(resolve_checkpoint(path))
    if ckpt.get("format") != FORMAT or "provenance" not in ckpt:
        raise DataError(f"{path}: a training checkpoint, not an exported network (no provenance)")
    return ckpt["provenance"]


def current_commit() -> str:
    """The commit of this checkout (``git describe``), or the package version outside one."""
    return code_version()["git"] or f"metagrasp {code_version()['mgdata']}"
