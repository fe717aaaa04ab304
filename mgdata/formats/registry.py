"""The recording formats, each a :class:`Format` registered by name, and which one a path holds.

A format is found from a path's content (its :attr:`Format.sniff`), never from its name, so a
renamed file still reads as what it is. Each verb asks the format for what it needs (read, write,
validate, count, meshes, migrate) instead of branching on its name, so a new format is one module that
builds a :class:`Format` and calls :func:`register_format` (docs/extending.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

from mgdata.files import remote
from mgdata.errors import DataError
from mgdata.formats.report import Report
from mgdata.episode.records import Episode

__all__ = ["DEFAULT_OUTPUT", "Format", "Migration", "WriteOptions", "format_of", "formats", "get_format", "kind",
           "local_path", "output_format", "register_format", "remote_head"]

#: The format an output is written in when its name matches no format's :attr:`Format.suffix`.
DEFAULT_OUTPUT = "zarr"


@dataclass(frozen=True)
class WriteOptions:
    """What a writer may use besides the episodes: ``name`` (the output's final file name), the
    Zarr-style root ``attrs``, ``late`` attributes known once every episode was read, and the
    ``meshes`` (content hash → :class:`~mgdata.episode.meshes.Mesh`) an output that carries meshes attaches."""

    name: str
    first: Episode
    attrs: dict
    late: Callable[[], dict]
    meshes: dict | None = None


@dataclass(frozen=True)
class Migration:
    """How ``metagrasp migrate`` upgrades one format's files (:func:`mgdata.migrate.migrate_path`).

    ``files`` names them for a message ("MCAP logs"). ``versions(path)``: the (schema, version) of
    each kind of record the file holds, the one that names the file first (a shard's root, then its
    episodes). ``rewrite(src, dst, transform, recover)``: write the upgraded copy at the fresh path
    ``dst``, every record's JSON passed through ``transform``, and return how many episodes it
    holds. ``cut(path)``: why the file is truncated, or None; a cut file is recovered (``recover``)
    into a new file only, never in place. Formats that cannot be cut leave ``cut`` None.
    """

    files: str
    versions: Callable[[str], list[tuple[str, str]]]
    rewrite: Callable[[str, str, Callable[[dict], dict], bool], int]
    cut: Callable[[str], str | None] | None = None


@dataclass(frozen=True)
class Format:
    """One recording format. Only ``name`` and ``sniff`` are required; a verb that needs a missing
    part refuses the file in one line. ``sniff(path)`` gets a local path or a URL and says, from
    the content and without raising, whether the path holds this format."""

    name: str
    sniff: Callable[[str], bool]
    read: Callable[[str], Iterable[Episode]] | None = None
    write: Callable[[str, Iterator[Episode], WriteOptions], int] | None = None
    validate: Callable[[str, Report], None] | None = None
    count: Callable[[str], int] | None = None
    meshes: Callable[[str], object] | None = None
    migrate: Migration | None = None
    suffix: str | None = None
    folder: bool = False
    seeks: bool = False


_FORMATS: dict[str, Format] = {}


def register_format(fmt: Format) -> Format:
    """Add ``fmt`` (or replace the one of its name); sniffed after those registered before it."""
    _FORMATS[fmt.name] = fmt
    return fmt


def formats() -> list[Format]:
    """Every registered format, in sniffing order."""
    return list(_FORMATS.values())


def get_format(name: str) -> Format:
    """The format registered as ``name``; DataError naming the known ones otherwise."""
    if name not in _FORMATS:
        raise DataError(f"unknown format {name!r}; known: {', '.join(_FORMATS)}")
    return _FORMATS[name]


def output_format(path: str) -> Format:
    """The format an output named ``path`` is written in: by its suffix, else :data:`DEFAULT_OUTPUT`."""
    for fmt in _FORMATS.values():
        if fmt.suffix and fmt.write and path.endswith(fmt.suffix):
            return fmt
    return get_format(DEFAULT_OUTPUT)


def local_path(path: str) -> str:
    """``path`` without a ``file://`` prefix."""
    return path[len("file://"):] if path.startswith("file://") else path


def remote_head(url: str, n: int) -> bytes | None:
    """The first ``n`` bytes of the object at ``url``, None where there is no object."""
    try:
        return remote.read_bytes(url, end=n) if remote.exists(url) else None
    except (FileNotFoundError, IsADirectoryError):
        return None


def format_of(path: str) -> Format:
    """The registered format ``path`` holds, from its content; DataError otherwise."""
    if remote.is_remote(path):
        for fmt in _FORMATS.values():
            if fmt.sniff(path):
                return fmt
        if remote_head(path, 1) is None:
            raise DataError(f"{path}: nothing there (no object, no Zarr store)")
        raise DataError(f"{path}: neither an MCAP file nor a Zarr store")
    local = local_path(path)
    if not os.path.exists(local):
        raise DataError(f"{path}: no such file or folder")
    for fmt in _FORMATS.values():
        if fmt.sniff(local):
            return fmt
    if os.path.isdir(local):
        raise DataError(f"{path}: a folder but not a Zarr v3 store (no zarr.json)")
    raise DataError(f"{path}: neither an MCAP file nor a Zarr store")


def kind(path: str) -> str:
    """The name of the format ``path`` holds (``"mcap"``, ``"zarr"``, or a registered one's)."""
    return format_of(path).name
