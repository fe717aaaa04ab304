"""``collect --out s3://bucket/run``: collect into a local stage folder, then upload it whole.

Object stores have no rename, no append and no lock, and a Zarr shard's partial-block writes are
read-modify-write; the kill-safety of a collection (MCAP parts flushed per episode, shards
committed per block, collect.json replaced atomically, the folder lock, ``--resume`` repairing
what a kill cut) rests on a local file system. So an object-store ``--out`` changes only where
the folder ends up: the run collects into a stage (a temporary folder, or ``--stage DIR``) exactly
as into a local ``--out``, and :func:`publish` uploads it when the run has finished — data first,
Zarr metadata next, ``collect.json`` last (:func:`mgdata.files.remote.upload`), so a reader of the URL
never finds a manifest naming files that are not there yet. ``--resume`` first downloads what the
URL holds into an empty stage; a stage that holds a run already (a failed run's, kept with the
command to continue it) is used as it is. A resumed run uploads only the files it changed.

Two runs into one URL are not kept apart (each locks its own stage); one run per URL.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from mgdata.files import remote
from mgdata.errors import DataError
from mgdata.files.lock import LOCK_FILE

from mgrobot.collect.config import COLLECT_FILE

__all__ = ["Stage", "open_stage", "publish"]


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    """``relative path → (size, mtime_ns)`` of every file in ``folder`` but the lock file."""
    out = {}
    for p in folder.rglob("*"):
        rel = p.relative_to(folder).as_posix()
        if p.is_file() and rel != LOCK_FILE:
            st = p.stat()
            out[rel] = (st.st_size, st.st_mtime_ns)
    return out


@dataclass
class Stage:
    """Where a run with an object-store ``--out`` collects: ``folder``, uploaded to ``url`` when it ends.

    ``temporary``: made for this run (removed once uploaded); ``fetched``: the files as downloaded,
    so :func:`publish` uploads only what the run changed."""

    url: str
    folder: str
    temporary: bool
    fetched: dict[str, tuple[int, int]] = field(default_factory=dict)

    def changed(self) -> list[str]:
        """The files the run wrote or changed since the stage was opened."""
        return sorted(rel for rel, stat in _snapshot(Path(self.folder)).items() if self.fetched.get(rel) != stat)

    def discard_if_unused(self) -> bool:
        """Remove a temporary stage the run never wrote to (a refused run); True when it is gone."""
        if self.temporary and not self.changed():
            shutil.rmtree(self.folder, ignore_errors=True)
            return True
        return False

    def hint(self) -> str:
        """How to continue a run that stopped: its files stay in the stage."""
        return f"its files are kept in {self.folder}: run again with --resume --stage {self.folder}"


def _config(doc_bytes: bytes, where: str) -> dict:
    try:
        return json.loads(doc_bytes).get("config", {})
    except (ValueError, AttributeError) as e:
        raise DataError(f"{where}: unreadable ({type(e).__name__}: {e})") from None


def open_stage(url: str, resume: bool, stage: str | os.PathLike | None = None) -> Stage:
    """Check ``url`` (reachable, empty unless ``resume``, a collection if not empty) and make the stage;
    with ``resume``, an empty stage gets what the URL holds. DataError says what to do otherwise."""
    held = [n for n in remote.listdir(url) if n != LOCK_FILE]
    if held and not resume:
        raise DataError(f"{url}: not empty; pass --resume to continue the collection there, or choose a new --out")
    if held and COLLECT_FILE not in held:
        raise DataError(f"{url}: not empty and holds no {COLLECT_FILE}, so it is no collection to resume; "
                        "choose a new --out")
    if stage is None:
        folder, temporary = Path(tempfile.mkdtemp(prefix="metagrasp-stage-")), True
    else:
        folder, temporary = Path(stage), False
        if folder.exists() and not folder.is_dir():
            raise DataError(f"--stage {stage}: exists and is not a folder")
    staged = folder.is_dir() and any(p.name != LOCK_FILE for p in folder.iterdir())
    if staged and not resume:
        raise DataError(f"--stage {stage}: not empty; pass --resume to continue the run staged there, or give an "
                        "empty --stage")
    if staged and held:  # the stage is newer than the URL (a run that stopped before its upload): same collection?
        mine = folder / COLLECT_FILE
        theirs = _config(remote.read_bytes(remote.join(url, COLLECT_FILE)), remote.join(url, COLLECT_FILE))
        if mine.is_file() and _config(mine.read_bytes(), str(mine)) != theirs:
            raise DataError(f"--stage {stage}: holds another collection than {url} (their {COLLECT_FILE} differ); "
                            "give an empty --stage")
    folder.mkdir(parents=True, exist_ok=True)
    if held and not staged:
        remote.download(url, folder)
        return Stage(url, str(folder), temporary, _snapshot(folder))
    return Stage(url, str(folder), temporary)  # nothing fetched: every file there goes up


def publish(stage: Stage) -> tuple[int, int, float]:
    """Upload what the run changed in the stage to its URL (collect.json last); remove a temporary stage.

    Returns (files, bytes, seconds)."""
    t0 = time.perf_counter()
    changed = stage.changed()
    sent = remote.upload(stage.folder, stage.url, skip=(LOCK_FILE,), last=(COLLECT_FILE,), only=changed)
    if stage.temporary:
        shutil.rmtree(stage.folder, ignore_errors=True)
    return len(changed), sent, time.perf_counter() - t0
