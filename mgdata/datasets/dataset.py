"""A collection folder as one input: ``collect.json`` (the manifest) beside its shards and MCAP parts.

``metagrasp collect --out D`` writes, per worker ``W``, ``D/shard-WWW.zarr`` and one MCAP part
``D/shard-WWW.part-KKK.mcap`` per session, and ``D/collect.json``. Every reader verb takes ``D``
itself (or a glob the shell left unexpanded) through :func:`expand_inputs`, which checks the
manifest against the folder first, so an incomplete folder is one clear error and never a
silently smaller dataset. ``D`` may be a URL (``s3://bucket/run``): the folder is listed and
its manifest read through fsspec (:mod:`mgdata.files.remote`). The manifest lists no files: what it
names follows from its worker count (one shard each) and from the part numbers on disk (a
session's part cannot be skipped).
"""

from __future__ import annotations

import glob
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

from mgdata.files import remote
from mgdata.errors import DataError
from mgdata.files.lock import LOCK_FILE
from mgdata.files.remote import is_remote
from mgdata.episode.schema import validate

__all__ = ["COLLECTION_SCHEMA", "KINDS", "MANIFEST", "Collection", "check_manifest", "expand_inputs", "is_collection",
           "iter_episodes", "iter_inputs", "open_dataset", "read_collection"]

MANIFEST = "collect.json"
COLLECTION_SCHEMA = "metagrasp.collection"  # schemas/collection/1.json
KINDS = ("zarr", "mcap", "any")

_PART = re.compile(r"^shard-(\d{3})\.part-(\d{3})\.mcap$")
_GLOB = re.compile(r"[*?[]")


@dataclass(frozen=True)
class Collection:
    """What a checked manifest names: the folder's shards and MCAP parts, in order."""

    path: str
    software_version: str
    workers: int
    samples: int
    sessions: int
    shards: tuple[str, ...]
    parts: tuple[str, ...]

    def files(self, kind: str = "any") -> list[str]:
        """The data files of one ``kind`` (``zarr``, ``mcap`` or ``any``: both, by name)."""
        if kind not in KINDS:
            raise ValueError(f"kind {kind!r} is not one of {', '.join(KINDS)}")
        chosen = {"zarr": self.shards, "mcap": self.parts, "any": self.shards + self.parts}[kind]
        return sorted(chosen, key=lambda p: Path(p).name)

    @property
    def ok(self) -> bool:
        return bool(self.shards)

    def line(self) -> str:
        """validate's line for the manifest itself (INVALID where it stands for no shard)."""
        state = "ok" if self.ok else "INVALID"
        return (f"{state} {os.path.join(self.path, MANIFEST)}: manifest (metagrasp {self.software_version}), "
                f"{len(self.shards)} shards, {len(self.parts)} parts, {self.samples} samples by {self.workers} "
                f"workers in {self.sessions} session{'s' * (self.sessions != 1)}")


def is_collection(path: str | os.PathLike) -> bool:
    """A folder holding a manifest: local, ``file://`` or at an fsspec URL (:mod:`mgdata.files.remote`).

    A URL named like a shard or a log (``.zarr``, ``.mcap``) is taken for one without asking the
    store, so that naming shards costs no round trip and no network before the reader opens them."""
    p = _local(os.fspath(path))
    if is_remote(p):
        return not p.rstrip("/").endswith((".zarr", ".mcap")) and remote.exists(remote.join(p, MANIFEST))
    return os.path.isfile(os.path.join(p, MANIFEST))


def _local(path: str) -> str:
    """``file://`` URLs as the local paths they name; everything else as it is."""
    return path[len("file://"):] if path.startswith("file://") else path


class _Folder:
    """The few folder operations :func:`read_collection` needs, on a local folder or at a URL."""

    def __init__(self, path: str):
        self.path, self.remote = path, is_remote(path)

    def join(self, *names: str) -> str:
        return remote.join(self.path, *names) if self.remote else os.path.join(self.path, *names)

    def read_text(self, name: str) -> str:
        return remote.read_bytes(self.join(name)).decode() if self.remote else Path(self.join(name)).read_text()

    def names(self) -> list[str]:
        return remote.listdir(self.path) if self.remote else os.listdir(self.path)

    def is_store(self, name: str) -> bool:
        """Whether ``name`` is a Zarr store (holds ``zarr.json``)."""
        inner = self.join(name, "zarr.json")
        return remote.exists(inner) if self.remote else os.path.isfile(inner)


def _field(doc: dict, where: str, name: str, kind: type, default=None):
    """``doc[name]`` checked for type (and ≥ 1 for counts); ``default`` where the manifest leaves it out."""
    if name not in doc:
        return default
    value = doc[name]
    if not isinstance(value, kind) or isinstance(value, bool) or (kind is int and value < 1):
        need = {int: "whole number ≥ 1", str: "string", dict: "JSON object", list: "JSON list"}[kind]
        raise DataError(f"{where}: not a collection manifest ({name!r} is {value!r}, not a {need})")
    return value


def check_manifest(doc: object, where: str) -> dict:
    """``doc``, refused unless a JSON object, and checked against its schema where it names one.

    A manifest without ``schema`` was written before the manifest had one; its readers check it
    as they always did (every field optional, the present ones type-checked): no migration hop
    can key a record that names no schema. A newer version is refused as for every record.
    """
    if not isinstance(doc, dict):
        raise DataError(f"{where}: not a collection manifest (a JSON {type(doc).__name__}, not an object)")
    if "schema" in doc:
        validate(COLLECTION_SCHEMA, doc, where)
    return doc


def read_collection(folder: str | os.PathLike) -> Collection:
    """Check ``folder``'s manifest and that every shard and part it names is there; DataError otherwise.

    The manifest names no files, so what is checked is derived: ``config.workers`` shards
    ``shard-000.zarr``…, and, once a session is recorded, each worker's parts numbered from 000
    without a gap (its episodes were logged before they reached the shard). A manifest without a
    worker count stands for the ``shard-*.zarr`` that are there.
    """
    folder = _local(os.fspath(folder)).rstrip("/") or "/"
    place = _Folder(folder)
    where = place.join(MANIFEST)
    try:
        doc = json.loads(place.read_text(MANIFEST))
    except (OSError, ValueError) as e:
        raise DataError(f"{where}: unreadable ({type(e).__name__}: {e})") from None
    check_manifest(doc, where)
    version = _field(doc, where, "software_version", str, "?")
    config = _field(doc, where, "config", dict, {})
    sessions = _field(doc, where, "sessions", list, [])
    workers = _field(config, where, "workers", int)
    samples = _field(config, where, "samples", int, 0)
    names = place.names()
    found: dict[int, dict[int, str]] = {}
    for name in names:
        m = _PART.match(name)
        if m:
            found.setdefault(int(m.group(1)), {})[int(m.group(2))] = place.join(name)
    if workers is None:
        ids = sorted(int(n[6:9]) for n in names if re.fullmatch(r"shard-\d{3}\.zarr", n))
    else:
        ids = list(range(workers))
    shards, parts = [], []
    for w in ids:
        name = f"shard-{w:03d}.zarr"
        shard = place.join(name)
        if not place.is_store(name):
            named = f"the manifest ({workers} workers) names" if workers else "holds"
            there = name in names if place.remote else os.path.lexists(shard)
            state = "is no Zarr store (no zarr.json)" if there else "is missing"
            raise DataError(f"{folder}: {named} {os.path.basename(shard)}, which {state}")
        shards.append(shard)
        numbers = found.get(w, {})
        last = max(numbers, default=0 if sessions else -1)
        for k in range(last + 1):
            if k not in numbers:
                raise DataError(f"{folder}: the manifest names shard-{w:03d}.part-{k:03d}.mcap, which is missing")
            parts.append(numbers[k])
    return Collection(folder, version, workers or len(shards), samples, len(sessions), tuple(shards), tuple(parts))


def _matches(arg: str) -> list[str]:
    if "://" in arg or os.path.lexists(arg) or not _GLOB.search(arg):
        return [arg]
    return sorted(glob.glob(arg)) or [arg]  # no match: the reader says the path does not exist


def iter_inputs(paths, kind: str = "zarr"):
    """``(collection, files)`` per input: a checked :class:`Collection` (or None) and the files it stands for.

    A collection folder gives its shards (``zarr``), MCAP parts (``mcap``) or both (``any``); an
    unexpanded glob its matches; the manifest or lock file named inside a collection (``D/*``
    from the shell) gives the checked collection and no file; anything else itself.
    """
    if kind not in KINDS:
        raise ValueError(f"kind {kind!r} is not one of {', '.join(KINDS)}")
    for arg in map(os.fspath, paths):
        for p in _matches(arg):
            parent, name = os.path.split(p)
            if is_collection(p):
                collection = read_collection(p)
                yield collection, collection.files(kind)
            elif name == MANIFEST and is_collection(parent or "."):
                yield read_collection(parent or "."), []
            elif name == LOCK_FILE and is_collection(parent or "."):
                continue
            else:
                yield None, [p]


def expand_inputs(paths, kind: str = "zarr") -> list[str]:
    """Each argument as concrete files (:func:`iter_inputs`), flattened in order.

    The manifest and lock file are never passed on; a folder that lacks what its manifest names
    raises :class:`DataError`.
    """
    return [f for _, files in iter_inputs(paths, kind) for f in files]


def _listed(paths) -> list:
    return [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)


def open_dataset(paths):
    """Zarr shards and collection folders (each its shards, the manifest checked first) as one
    :class:`mgdata.zarr.Dataset`: the Python side of what every reader verb takes."""
    from mgdata.zarr import open_dataset as open_shards

    return open_shards(expand_inputs(_listed(paths), "zarr"))


def iter_episodes(paths):
    """Every episode of MCAP files, Zarr shards and collection folders (a folder's shards), in order."""
    from mgdata.formats import iter_episodes as iter_files

    yield from iter_files(expand_inputs(_listed(paths), "zarr"))
