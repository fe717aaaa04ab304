"""Which episodes ``view`` and ``replay`` show: ``--episodes 0-9,15``, ``--label``, ``--object``.

An episode is picked by its id (the ``episode_id`` the viewer's summary shows, unique within a
collection; an id that several files share picks each of them), its label and the id of the object
it grasped at. :func:`parse_ids` turns the flag's text into closed ranges, :func:`matches` is the
numpy test of a batch against them, and :func:`select` applies it to an episode stream lazily, so a
large collection is still read once, a batch at a time.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from mgdata.errors import DataError
from mgdata.episode.records import Episode

__all__ = ["LABELS", "Selection", "matches", "parse_ids", "select"]

LABELS = {"failure": 0, "success": 1}
_BATCH = 256


def parse_ids(text: str) -> np.ndarray:
    """``"0-9,15"`` → the closed ranges ``[[0, 9], [15, 15]]`` (int64, shape (k, 2)); ValueError on bad text."""
    ranges = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise ValueError(f"{part.strip()!r} is not an id or a range A-B of ids") from None
        if a < 0 or b < a:
            raise ValueError(f"{part.strip()!r}: ids are non-negative, a range A-B has A <= B")
        ranges.append((a, b))
    return np.array(ranges, np.int64).reshape(-1, 2)


def matches(ids: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """Which ``ids`` lie in any of the closed ``ranges`` (k, 2): one broadcast comparison."""
    ids = np.asarray(ids, np.int64)[:, None]
    return ((ids >= ranges[:, 0]) & (ids <= ranges[:, 1])).any(axis=1)


@dataclass(frozen=True)
class Selection:
    """The episodes to show: ids in ``ranges`` (None: all), of ``label`` (0/1, None: both), grasping at
    one of ``objects`` (an instance ``mug#2`` of a pile counts as ``mug``; empty: any)."""

    ranges: np.ndarray | None = None
    label: int | None = None
    objects: frozenset[str] = frozenset()

    @property
    def everything(self) -> bool:
        return self.ranges is None and self.label is None and not self.objects

    def mask(self, episodes: list[Episode]) -> np.ndarray:
        keep = np.ones(len(episodes), bool)
        if self.ranges is not None:
            keep &= matches([e.episode_id for e in episodes], self.ranges)
        if self.label is not None:
            keep &= np.array([e.label for e in episodes]) == self.label
        if self.objects:
            keep &= np.isin([e.objects[0].id.split("#")[0] for e in episodes], sorted(self.objects))
        return keep

    def describe(self) -> str:
        parts = [f"--episodes {','.join(f'{a}-{b}' if b > a else str(a) for a, b in self.ranges)}"
                 if self.ranges is not None else "",
                 f"--label {next(k for k, v in LABELS.items() if v == self.label)}" if self.label is not None else "",
                 " ".join(f"--object {o}" for o in sorted(self.objects))]
        return " ".join(p for p in parts if p)


def select(episodes: Iterable[Episode], selection: Selection | None) -> Iterator[Episode]:
    """The episodes ``selection`` keeps, in order; a DataError before the first one is yielded
    when it keeps none, so nothing is opened or written for an empty selection."""
    episodes = iter(episodes)
    if selection is None or selection.everything:
        return episodes
    kept = _kept(episodes, selection)
    first = next(kept, None)
    if first is None:
        raise DataError(f"no episodes match {selection.describe()}")
    return itertools.chain([first], kept)


def _kept(episodes: Iterator[Episode], selection: Selection) -> Iterator[Episode]:
    while batch := list(itertools.islice(episodes, _BATCH)):
        yield from itertools.compress(batch, selection.mask(batch))
