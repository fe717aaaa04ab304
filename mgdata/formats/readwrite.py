"""One way to read or write episodes whatever the format: each path's registered :class:`Format` does it."""

from __future__ import annotations

import dataclasses
import os
from typing import Callable, Iterable, Iterator

from mgdata.files import remote
from mgdata.files.atomic import atomic_path
from mgdata.errors import DataError
from mgdata.formats.registry import WriteOptions, format_of, get_format, local_path, output_format
from mgdata.episode.records import Episode

__all__ = ["Merge", "iter_episodes", "write_episodes"]


def iter_episodes(paths: str | list[str]) -> Iterator[Episode]:
    """Every episode of one or many files or stores of any registered format, in order."""
    for path in [paths] if isinstance(paths, str) else paths:
        fmt = format_of(path)
        if fmt.read is None:
            raise DataError(f"{path}: {fmt.name} files cannot be read as episodes")
        yield from fmt.read(path)


class Merge:
    """Every episode of several inputs in order, with episode ids unique across them.

    An input whose ids repeat an earlier input's is refused (the merged file would hold two
    episodes under one id, which validate rejects and resume logic cannot tell apart), or, with
    ``renumber``, shifted past them: its ids all grow by one offset, so their order is kept and
    the original id is ``id - offset``. :attr:`renumbered` records each shifted input, for the
    output's attributes; each episode still names its source shard in ``meta["shard"]``.
    """

    def __init__(self, sources: list[str], renumber: bool = False):
        self.sources, self.renumber = list(sources), renumber
        self.renumbered: list[dict] = []

    def __iter__(self) -> Iterator[Episode]:
        earlier: set[int] = set()
        for src in self.sources:
            offset, mine, n = None, set(), 0
            for ep in iter_episodes(src):
                if offset is None:
                    top = max(earlier, default=-1)
                    offset = top + 1 - ep.episode_id if self.renumber and ep.episode_id <= top else 0
                eid = ep.episode_id + offset
                if eid in earlier:
                    fix = ("its ids are not increasing, so one offset cannot shift them clear; convert it alone "
                           "first" if self.renumber else
                           "pass --renumber to shift its ids past the earlier inputs' (the offsets are recorded "
                           "in the output), or convert the inputs separately")
                    raise DataError(f"{src}: episode id {ep.episode_id} is already used by an earlier input; {fix}")
                mine.add(eid)
                n += 1
                yield dataclasses.replace(ep, episode_id=eid) if offset else ep
            if offset:
                self.renumbered.append({"source": src, "offset": offset, "episodes": n})
            earlier |= mine

    def attrs(self) -> dict:
        """What the output records about the merge: the renumbered inputs, if any."""
        return {"renumbered": self.renumbered} if self.renumbered else {}


def write_episodes(path: str, episodes: Iterable[Episode], out_kind: str | None = None, *, overwrite: bool = False,
                   late_attrs: Callable[[], dict] | None = None, meshes: dict | None = None, **zarr_attrs) -> int:
    """Write ``episodes`` to a new file or store of the format named ``out_kind`` (else chosen by the
    suffix, :func:`~mgdata.formats.output_format`).

    A local output is written through :func:`mgdata.files.atomic.atomic_path`: a failed or killed
    write leaves no ``path`` (an existing one, replaced with ``overwrite``, stays as it was), and
    a killed run's temporary is removed by the next write of ``path``. A URL is written in place
    (object stores have no rename). ``late_attrs``: attributes known only once every episode has
    been read (a :class:`Merge`'s), stored in the Zarr root or as MCAP metadata ``metagrasp.convert``.
    ``meshes`` (content hash → :class:`~mgdata.episode.meshes.Mesh`): an MCAP output attaches them (a Zarr
    shard holds none).
    """
    fmt = get_format(out_kind) if out_kind else output_format(path)
    if fmt.write is None:
        raise DataError(f"{path}: {fmt.name} files cannot be written")
    local = local_path(path)
    if os.path.exists(local) and not overwrite:
        raise DataError(f"{path}: already exists; choose a new output path")
    if remote.is_remote(path) and remote.exists(path):  # a writer would append to the store that is there
        if not overwrite:
            raise DataError(f"{path}: already exists; choose a new output path")
        fs, key = remote.filesystem(path)
        fs.rm(key, recursive=True)  # no rename on an object store: the old output goes first
    it = iter(episodes)
    first = next(it, None)
    if first is None:
        raise DataError("no episodes to write")
    options = WriteOptions(local.rstrip("/").rsplit("/", 1)[-1], first, zarr_attrs, late_attrs or dict, meshes)
    if "://" in path and not path.startswith("file://"):
        return fmt.write(path, _chain(first, it), options)
    with atomic_path(local) as tmp:
        return fmt.write(str(tmp), _chain(first, it), options)


def _chain(first, rest):
    yield first
    yield from rest
