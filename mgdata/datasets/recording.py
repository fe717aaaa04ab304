"""The sink a collector streams episodes into: per worker, MCAP parts (durable per episode) and one Zarr shard.

A collection folder holds, per worker ``W``, the shard ``shard-WWW.zarr`` and one MCAP part
``shard-WWW.part-KKK.mcap`` per session (a closed or killed MCAP file cannot be appended to).
An episode goes to the log first (on disk when :meth:`ShardSink.write` returns), then to the
shard, which commits whole blocks; so a killed writer loses only the episode in flight, and
opening the sink again appends to the shard what the logs hold beyond its committed count.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Mapping
from pathlib import Path

from mgdata.errors import DataError
from mgdata.mcap import McapReader, McapWriter, TruncatedMcapWarning
from mgdata.episode.meshes import Mesh
from mgdata.episode.records import Episode
from mgdata.zarr import DEFAULT_BLOCK, ZarrShard, ZarrWriter

__all__ = ["ShardSink", "part_name", "shard_name"]

_PART = re.compile(r"^shard-(\d{3})\.part-(\d{3})\.mcap$")


def shard_name(worker: int) -> str:
    """``shard-WWW``: the stem of worker ``worker``'s shard and MCAP parts, and the episodes' ``shard``."""
    return f"shard-{worker:03d}"


def part_name(worker: int, part: int) -> str:
    """The file name of worker ``worker``'s MCAP part number ``part``."""
    return f"{shard_name(worker)}.part-{part:03d}.mcap"


class ShardSink:
    """Where one worker's episodes go: its MCAP log (durable per episode) and Zarr shard (durable per block).

    ``ids`` are the episode ids the worker owns, in order. Opening the sink recovers: the shard
    keeps its committed samples, and the episodes the MCAP parts hold beyond them are appended, so
    :attr:`done` episodes of ``ids`` are in the shard. ``attrs`` go into a new shard's root attributes.
    ``meshes`` (content hash → :class:`~mgdata.episode.meshes.Mesh`): every part then carries the meshes of
    its own episodes (each part is readable alone), see :class:`~mgdata.mcap.McapWriter`.
    ``has_depth``: every episode carries its pre-grasp depth (a new shard's layout; an existing one must match).
    """

    def __init__(self, out_dir: str | os.PathLike, worker: int, ids: range, *, image_size: int,
                 block: int = DEFAULT_BLOCK, attrs: dict | None = None, meshes: Mapping[str, Mesh] | None = None,
                 has_depth: bool = False):
        self.dir, self.worker, self.ids, self.meshes = Path(out_dir), worker, ids, meshes
        self.name = shard_name(worker)
        self.path = self.dir / f"{self.name}.zarr"
        self.zarr = ZarrWriter(self.path, block=block, attrs=attrs, image_size=(image_size, image_size),
                               has_depth=has_depth)
        self.committed = self.zarr.count
        self.positives = 0
        if self.committed:
            shard = ZarrShard(self.path)
            stored = shard.episode_ids()
            if stored.tolist() != list(ids[:self.committed]):
                raise DataError(f"{self.path}: holds episode ids {stored[0]}..{stored[-1]}, not worker {worker}'s "
                                f"{ids.start}..{ids.stop - 1}; it was collected with other settings")
            self.positives = int(shard.labels().sum())
        self.done = self.committed
        self.truncated_parts = 0
        self._recover()
        self.recovered = self.done - self.committed
        self.mcap: McapWriter | None = None
        self.mcap_path: Path | None = None

    def parts(self) -> list[Path]:
        """This worker's MCAP parts in session order."""
        found = []
        for p in self.dir.iterdir():
            m = _PART.match(p.name)
            if m and int(m.group(1)) == self.worker:
                found.append((int(m.group(2)), p))
        return [p for _, p in sorted(found)]

    def _recover(self) -> None:
        """Append to the shard, in id order, the logged episodes it has not committed; stop at a gap."""
        for part in self.parts():
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", TruncatedMcapWarning)
                for episode in McapReader(part).episodes():
                    position = episode.episode_id - self.ids.start
                    if position < self.done:
                        continue
                    if position > self.done:  # a missing log: the ids from here on are collected again
                        return
                    self.zarr.append(episode)
                    self.positives += episode.label
                    self.done += 1
            self.truncated_parts += any(issubclass(w.category, TruncatedMcapWarning) for w in caught)

    @property
    def negatives(self) -> int:
        return self.done - self.positives

    def open_log(self) -> Path:
        """Start this session's MCAP part; :meth:`write` does so at the first episode, so a session
        with nothing left to collect adds no part."""
        parts = self.parts()
        k = int(_PART.match(parts[-1].name).group(2)) + 1 if parts else 0
        self.mcap_path = self.dir / part_name(self.worker, k)
        self.mcap = McapWriter(self.mcap_path, meshes=self.meshes)
        return self.mcap_path

    def write(self, episode: Episode) -> None:
        """Log ``episode`` (on disk when this returns), then hand it to the shard."""
        if self.mcap is None:
            self.open_log()
        self.mcap.write(episode)
        self.zarr.append(episode)
        self.positives += episode.label
        self.done += 1

    def close(self) -> None:
        """Commit the shard's tail and finish the log (summary and footer)."""
        try:
            self.zarr.close()
        finally:
            if self.mcap is not None:
                self.mcap.close()

    def __enter__(self) -> "ShardSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
