"""The augmented training set (6,370 × 22 = 140,140, docs/DESIGN.md §4) as a lazy view over episode shards.

Item j of a dataset is variant ``variant[j]`` of trainable source sample ``source[j]``, ordered
by source then by variant, so with nothing skipped j → (j // 22, j % 22) exactly as
:func:`mgdata.augment.item` says. Two kinds of pair never enter the index, and both are counted,
never dropped silently:

- an untrainable episode (reason "unconfirmed": :attr:`Episode.trainable`) yields no item at all
  (:attr:`AugmentedView.untrainable`);
- a variant whose rotation moves the grasp centre out of the image (possible only within ~14 px
  of a 224² image's corners) is skipped and listed in :attr:`AugmentedView.skipped`; it then
  shifts every later j by one, which the materialized shard (:mod:`mgdata.zarr.augmented`)
  shares, so j stays the same item in both forms.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mgdata.augment.transform import VARIANTS, augment, augment_depth, matrix
from mgdata.errors import DataError
from mgdata.episode.records import TrainingSample, provenance
from mgdata.zarr.episodes import Dataset, ZarrShard, open_dataset
from mgdata.zarr.store import has_post_depth

__all__ = ["AugmentedView", "EpisodeTable", "check_variants", "landing", "read_training", "read_training_depth"]


def check_variants(variants: Sequence) -> tuple[tuple[bool, float], ...]:
    """The variants as (flip, degrees) pairs, refused when empty, repeated or out of augment()'s range."""
    out = []
    for pair in variants:
        try:
            flip, degrees = pair
        except (TypeError, ValueError):
            raise DataError(f"variants: {pair!r} is not a (flip, degrees) pair") from None
        if not isinstance(flip, (bool, np.bool_)):
            raise DataError(f"variants: flip {flip!r} must be a bool")
        if isinstance(degrees, (bool, np.bool_)) or not isinstance(degrees, (int, float, np.integer, np.floating)) \
                or not (math.isfinite(degrees) and -180 <= degrees <= 180):
            raise DataError(f"variants: degrees {degrees!r} must be a number in [-180, 180]")
        out.append((bool(flip), int(degrees) if isinstance(degrees, (int, np.integer)) else float(degrees)))
    if not out:
        raise DataError("variants: at least one (flip, degrees) pair is needed")
    if len({(f, float(d)) for f, d in out}) != len(out):
        raise DataError("variants: a (flip, degrees) pair is listed twice")
    return tuple(out)


_SCENES: dict[tuple[str, int, int], tuple[np.ndarray, tuple]] = {}


def _scene_columns(shard: ZarrShard) -> tuple[np.ndarray, tuple[tuple[str, ...], ...]]:
    """(trainable, object ids) per sample, from the episodes' raw JSON (so an older episode minor reads too).

    Cached per process: parsing is the slow part of opening a dataset (≈ 0.5 ms a real episode,
    its trajectory included), and a shard's committed samples never change.
    """
    key = (shard.path, len(shard), shard.attrs["next_episode_id"])
    if key not in _SCENES:
        metas = shard.metas()
        _SCENES[key] = (np.array([m["grasp"]["reason"] != "unconfirmed" for m in metas], bool),
                        tuple(tuple(o["id"] for o in m["scene"]["objects"]) for m in metas))
    return _SCENES[key]


@dataclass(frozen=True)
class EpisodeTable:
    """Per-sample columns of an episode dataset, read once and without images: all a planner needs."""

    paths: tuple[str, ...]
    names: tuple[str, ...]
    starts: np.ndarray  # shard k holds global samples [starts[k], starts[k + 1])
    blocks: tuple[int, ...]  # samples per shard file, per shard
    height: int
    width: int
    episode_id: np.ndarray
    label: np.ndarray
    u: np.ndarray
    v: np.ndarray
    angle: np.ndarray
    trainable: np.ndarray
    objects: tuple[tuple[str, ...], ...]
    has_depth: bool = False  # every shard carries the depth of each sample's view (pre-grasp and post)

    @classmethod
    def read(cls, dataset: Dataset) -> "EpisodeTable":
        scenes = [_scene_columns(s) for s in dataset.shards]
        attrs = dataset.shards[0].attrs if dataset.shards else {"image_height": 1, "image_width": 1}
        return cls(
            paths=tuple(s.path for s in dataset.shards), names=tuple(s.name for s in dataset.shards),
            starts=np.cumsum([0, *(len(s) for s in dataset.shards)]),
            blocks=tuple(s.block_size for s in dataset.shards),
            height=attrs["image_height"], width=attrs["image_width"],
            episode_id=dataset.column("episode_id"), label=dataset.column("label"), u=dataset.column("u"),
            v=dataset.column("v"), angle=dataset.column("angle"),
            trainable=np.concatenate([t for t, _ in scenes]) if scenes else np.zeros(0, bool),
            objects=tuple(ids for _, objects in scenes for ids in objects),
            has_depth=bool(dataset.shards) and all(has_post_depth(s.attrs) for s in dataset.shards))

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, i: int) -> tuple[int, int]:
        k = int(np.searchsorted(self.starts, i, side="right")) - 1
        return k, int(i - self.starts[k])

    def sample(self, i: int, rgb: np.ndarray, mask: np.ndarray) -> TrainingSample:
        """Sample i's training sample around its images, with the scalar types Episode.sample() gives."""
        return TrainingSample(rgb, mask, int(self.u[i]), int(self.v[i]), float(self.angle[i]), int(self.label[i]))


def _by_outcome(shard: ZarrShard, start: int, stop: int, label: np.ndarray, post: tuple[str, ...],
                pre: tuple[str, ...]) -> tuple[np.ndarray, ...]:
    """Arrays ``post`` for the successes of episodes [start, stop) and ``pre`` for the failures, pairwise,
    in one whole-block read of only the arrays the block's outcomes need."""
    ok = np.asarray(label, bool)
    names = (list(post) if ok.any() else []) + (list(pre) if not ok.all() else [])
    data = shard.block(start, stop, names or list(pre))
    if ok.all() and len(ok):
        return tuple(data[n] for n in post)
    if not ok.any():
        return tuple(data[n] for n in pre)
    return tuple(np.where(ok.reshape(-1, *[1] * (data[a].ndim - 1)), data[a], data[b]) for a, b in zip(post, pre))


def read_training(shard: ZarrShard, start: int, stop: int, label: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """rgb and mask of the training samples of episodes [start, stop) in whole-block reads: the post-grasp
    images of a success, the pre-grasp ones of a failure (as :meth:`Episode.sample`)."""
    return _by_outcome(shard, start, stop, label, ("post_rgb", "post_mask"), ("pre_rgb", "pre_mask"))


def read_training_depth(shard: ZarrShard, start: int, stop: int, label: np.ndarray) -> np.ndarray:
    """The raw depth (m, 0 = no reading) of the training samples of episodes [start, stop), the view
    :func:`read_training` gives their images: the post view's of a success, the pre-grasp one of a
    failure (as :meth:`Episode.sample_depth`). A shard without the post view's depth is refused."""
    if not has_post_depth(shard.attrs):
        raise DataError(f"{shard.path}: no post_depth (the shard's depth, if any, is the pre-grasp view's only, "
                        f"as recorded before episode v1.5), so a positive's sample has no depth of its own view; "
                        f"re-collect it (`metagrasp migrate` cannot recover that view)")
    return _by_outcome(shard, start, stop, label, ("post_depth",), ("depth",))[0]


def _inside(M: np.ndarray, u: float, v: float, height: int, width: int) -> bool:
    """augment()'s own test that the centre stays in the image, for one sample."""
    x, y = M @ (float(u), float(v), 1.0)
    return bool(-0.5 <= x < width - 0.5 and -0.5 <= y < height - 0.5)


def landing(table: EpisodeTable, variants: Sequence[tuple[bool, float]]) -> np.ndarray:
    """(samples, variants) bool: whether each variant keeps the grasp centre in the image. Vectorized, with
    the few samples within 1e-6 px of the border re-tested exactly as augment() tests them."""
    u, v = table.u.astype(np.float64), table.v.astype(np.float64)
    h, w = table.height, table.width
    out = np.zeros((len(u), len(variants)), bool)
    for k, (flip, degrees) in enumerate(variants):
        M = matrix(h, w, flip, degrees)
        x, y = M[0, 0] * u + M[0, 1] * v + M[0, 2], M[1, 0] * u + M[1, 1] * v + M[1, 2]
        out[:, k] = (-0.5 <= x) & (x < w - 0.5) & (-0.5 <= y) & (y < h - 0.5)
        margin = np.minimum.reduce([np.abs(x + 0.5), np.abs(x - (w - 0.5)), np.abs(y + 0.5), np.abs(y - (h - 0.5))])
        for i in np.flatnonzero(margin < 1e-6):
            out[i, k] = _inside(M, u[i], v[i], h, w)
    return out


def _as_dataset(dataset_or_paths) -> Dataset:
    return dataset_or_paths if isinstance(dataset_or_paths, Dataset) else open_dataset(dataset_or_paths)


class AugmentedView(Sequence):
    """Item j → augment() of its source's training sample under its variant, computed on access.

    Holds no open store when pickled: each process reopens the shards on first access.
    """

    def __init__(self, dataset_or_paths, variants: Sequence = VARIANTS):
        dataset = _as_dataset(dataset_or_paths)
        self._dataset, self._pid = dataset, os.getpid()
        self.table = EpisodeTable.read(dataset)
        self.variants = check_variants(variants)
        self.inside = landing(self.table, self.variants)
        trainable = self.table.trainable[:, None]
        self.source, self.variant = (a.astype(np.int64) for a in np.nonzero(self.inside & trainable))
        rows, cols = np.nonzero(~self.inside & trainable)
        #: (source episode id, flip, degrees) of each variant left out because the grasp would leave the image.
        self.skipped = tuple((int(self.table.episode_id[i]), *self.variants[k]) for i, k in zip(rows, cols))
        #: Episodes without a training sample (unconfirmed grasps), hence without items.
        self.untrainable = int((~self.table.trainable).sum())

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_dataset": None}

    def _shards(self) -> list[ZarrShard]:
        if self._dataset is None or self._pid != os.getpid():
            self._dataset, self._pid = open_dataset(list(self.table.paths)), os.getpid()
        return self._dataset.shards

    def __len__(self) -> int:
        return len(self.source)

    def _index(self, j) -> int:
        j = int(j)
        if j < 0:
            j += len(self)
        if not 0 <= j < len(self):
            raise IndexError(f"augmented item {j} is outside [0, {len(self)})")
        return j

    def item(self, j: int) -> tuple[int, bool, float]:
        """(global index of the source episode in the dataset, flip, degrees) of item j."""
        j = self._index(j)
        return (int(self.source[j]), *self.variants[self.variant[j]])

    def __getitem__(self, j: int) -> TrainingSample:
        i, flip, degrees = self.item(j)
        k, local = self.table.locate(i)
        rgb, mask = read_training(self._shards()[k], local, local + 1, self.table.label[i:i + 1])
        return augment(self.table.sample(i, rgb[0], mask[0]), flip, degrees)

    def depth(self, j: int) -> np.ndarray | None:
        """Item j's depth (m, 0 = no reading) under its variant, of the view :meth:`__getitem__` gives its
        image (:func:`read_training_depth`); None where the shards carry no such depth."""
        if not self.table.has_depth:
            return None
        i, flip, degrees = self.item(j)
        k, local = self.table.locate(i)
        raw = read_training_depth(self._shards()[k], local, local + 1, self.table.label[i:i + 1])[0]
        return augment_depth(raw, flip, degrees)

    def provenance(self, j: int) -> dict:
        """The schema-valid provenance record (metagrasp.augmented_sample) of item j."""
        i, flip, degrees = self.item(j)
        return provenance(int(self.table.episode_id[i]), self.table.names[self.table.locate(i)[0]], flip, degrees)

    def labels(self) -> np.ndarray:
        return self.table.label[self.source]

    def object_ids(self) -> list[tuple[str, ...]]:
        """Per item, the ids of its scene's objects (for object-level splits)."""
        return [self.table.objects[i] for i in self.source]
