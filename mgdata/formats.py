"""Which format a path holds, and one way to read or write episodes whatever the format (docs/DESIGN.md §4)."""

from __future__ import annotations

import os
from typing import Iterable, Iterator

from mgdata.atomic import atomic_path
from mgdata.errors import DataError
from mgdata.records import Episode

__all__ = ["MCAP_MAGIC", "iter_episodes", "kind", "write_episodes"]

MCAP_MAGIC = b"\x89MCAP0\r\n"


def kind(path: str) -> str:
    """``"mcap"`` or ``"zarr"`` from the file's content (not its name); DataError otherwise."""
    if "://" in path and not path.startswith("file://"):
        return "zarr"
    local = path[len("file://"):] if path.startswith("file://") else path
    if os.path.isdir(local):
        if os.path.exists(os.path.join(local, "zarr.json")):
            return "zarr"
        raise DataError(f"{path}: a folder but not a Zarr v3 store (no zarr.json)")
    if not os.path.exists(local):
        raise DataError(f"{path}: no such file or folder")
    with open(local, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head == MCAP_MAGIC:
        return "mcap"
    raise DataError(f"{path}: neither an MCAP file nor a Zarr store")


def iter_episodes(paths: str | list[str]) -> Iterator[Episode]:
    """Every episode of one or many MCAP files / Zarr shards, in order."""
    from mgdata.mcap import read_mcap
    from mgdata.zarr import open_dataset

    for path in [paths] if isinstance(paths, str) else paths:
        if kind(path) == "mcap":
            yield from read_mcap(path)
        else:
            yield from open_dataset([path]).iter_episodes()


def write_episodes(path: str, episodes: Iterable[Episode], out_kind: str | None = None, **zarr_attrs) -> int:
    """Write ``episodes`` to a new MCAP file or Zarr shard (chosen by ``out_kind`` or the suffix).

    A local output is written through :func:`mgdata.atomic.atomic_path`: a failed or killed
    write leaves no ``path``. A URL is written in place (object stores have no rename).
    """
    out_kind = out_kind or ("mcap" if path.endswith(".mcap") else "zarr")
    local = path[len("file://"):] if path.startswith("file://") else path
    if os.path.exists(local):
        raise DataError(f"{path}: already exists; choose a new output path")
    it = iter(episodes)
    first = next(it, None)
    if first is None:
        raise DataError("no episodes to write")
    episodes = _chain(first, it)
    if "://" in path and not path.startswith("file://"):
        return _write(path, local, episodes, first, out_kind, zarr_attrs)
    with atomic_path(local) as tmp:
        return _write(str(tmp), local, episodes, first, out_kind, zarr_attrs)


def _write(target: str, local: str, episodes: Iterator[Episode], first: Episode, out_kind: str, zarr_attrs) -> int:
    from mgdata.mcap import McapWriter
    from mgdata.zarr import ZarrWriter

    n = 0
    if out_kind == "mcap":
        with McapWriter(target) as w:
            for ep in episodes:
                w.write(ep)
                n += 1
    else:
        attrs = {"shard": local.rstrip("/").rsplit("/", 1)[-1], **zarr_attrs}
        with ZarrWriter(target, image_size=(first.camera.height, first.camera.width),
                        has_depth=first.depth is not None, attrs=attrs) as w:
            for ep in episodes:
                w.append(ep)
                n += 1
    return n


def _chain(first, rest):
    yield first
    yield from rest
