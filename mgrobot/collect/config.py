"""What a collection is: :class:`CollectConfig` (declared in :mod:`mgrobot.options`), and the run
record ``collect.json`` in its folder.

A run lives in one folder ``DIR``: ``collect.json`` (the configuration and one line per session)
beside the shards and MCAP parts of :mod:`mgdata.datasets.recording`. Every engine that runs workers
(the local pool, Ray tasks) prepares the folder with :func:`prepare_run` and records each
finished session with :func:`write_record`.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import replace
from pathlib import Path

from mgdata import __version__
from mgdata.files.atomic import write_json
from mgdata.datasets.dataset import COLLECTION_SCHEMA, MANIFEST, check_manifest
from mgdata.errors import DataError
from mgdata.files.lock import LOCK_FILE, refuse_if_held
from mgdata.datasets.recording import shard_name
from mgdata.episode.schema import CURRENT

from mgrobot.collect.repair import logged_episodes
from mgrobot.errors import FieldError
from mgrobot.options import MAX_PILE, CollectConfig

__all__ = ["COLLECT_FILE", "MAX_PILE", "CollectConfig", "check_run", "pin_checkpoint",
           "prepare_run", "shard_name", "stored_config", "write_record"]

COLLECT_FILE = MANIFEST  # the collection manifest every reader expands a folder by


def _read_record(out_dir: str | os.PathLike) -> dict | None:
    """collect.json, checked; where it does not pass and another run holds the folder, that run's lock
    refusal instead (it names the writer, which the record's error would not)."""
    path = Path(out_dir) / COLLECT_FILE
    if not path.is_file():
        return None
    try:
        try:
            doc = json.loads(path.read_text())
        except ValueError as e:
            raise DataError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
        return check_manifest(_mended(doc, out_dir), str(path))
    except DataError:
        refuse_if_held(out_dir)
        raise


def _mended(doc, out_dir) -> object:
    """``doc`` with the unfinished session line an earlier metagrasp wrote without ``episodes`` (the repair
    line of a resume that was killed) given the logs' count, so such a folder resumes and validates again."""
    sessions = doc.get("sessions") if isinstance(doc, dict) else None
    if isinstance(sessions, list):
        for line in sessions:
            if isinstance(line, dict) and line.get("finished") is False and "episodes" not in line:
                line["episodes"] = logged_episodes(out_dir)
    return doc


def stored_config(out_dir: str | os.PathLike) -> CollectConfig | None:
    """The configuration recorded in ``out_dir``/collect.json, or None where there is none."""
    doc = _read_record(out_dir)
    if doc is None:
        return None
    try:
        return CollectConfig.from_dict({**doc["config"], "out": str(out_dir)})
    except (ValueError, KeyError, TypeError) as e:  # a bad value in the file is no flag of this command
        raise DataError(f"{Path(out_dir) / COLLECT_FILE}: unreadable ({type(e).__name__}: {e})") from None


def write_record(config: CollectConfig, sessions: list[dict]) -> None:
    """``config.out``/collect.json, replaced atomically so a kill never leaves half of it."""
    doc = {"schema": COLLECTION_SCHEMA, "schema_version": CURRENT[COLLECTION_SCHEMA], "software_version": __version__,
           "config": config.settings(), "sessions": sessions}
    write_json(Path(config.out) / COLLECT_FILE, doc, indent=2)


def check_run(config: CollectConfig, resume: bool) -> list[dict]:
    """Whether ``config.out`` takes this run, touching nothing; returns the earlier sessions.

    ``resume`` continues a collection in a non-empty folder whose collect.json holds the same
    configuration; without it such a folder is refused (its lock file alone does not count).
    """
    if not config.out:
        raise FieldError("out", "give the folder to collect into")
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: exists and is not a folder; choose another --out")
    busy = out.is_dir() and any(p.name != LOCK_FILE for p in out.iterdir())
    if busy and not resume:
        raise DataError(f"{out}: not empty; pass --resume to continue the collection there, or choose a new --out")
    if not busy:
        return []
    stored = stored_config(out)
    if stored is None:
        raise DataError(f"{out}: not empty and holds no {COLLECT_FILE}, so it is no collection to resume; "
                        "choose a new --out")
    changed = stored.differences(config)
    if changed:
        raise DataError(f"{out} was collected with {', '.join(changed)}; --resume cannot change that "
                        "(drop those flags, or collect into a new --out)")
    return _read_record(out).get("sessions", [])


def pin_checkpoint(config: CollectConfig, resume: bool) -> CollectConfig:
    """``config`` with the content hash of its network checkpoint as the file holds it now, whatever hash
    it carried: so a resume (:func:`check_run`) refuses the same path holding another network. A
    collection recorded before the hash was kept resumes without one."""
    if not config.checkpoint:
        return config
    stored = stored_config(config.out) if resume and config.out else None
    if stored is not None and stored.checkpoint and not stored.checkpoint_sha256:
        return replace(config, checkpoint_sha256="")
    try:
        with open(config.checkpoint, "rb") as f:
            digest = hashlib.file_digest(f, "sha256").hexdigest()
    except OSError as e:
        raise DataError(f"checkpoint {config.checkpoint}: unreadable ({e.strerror or e})") from None
    return replace(config, checkpoint_sha256=digest)


def prepare_run(config: CollectConfig, resume: bool) -> list[dict]:
    """:func:`check_run`, then record the config in ``config.out``; returns the earlier sessions.

    The caller holds the folder's lock (:class:`mgdata.files.lock.FolderLock`), so what was checked
    still holds when the workers start.
    """
    sessions = check_run(config, resume)
    Path(config.out).mkdir(parents=True, exist_ok=True)
    write_record(config, sessions)
    return sessions
