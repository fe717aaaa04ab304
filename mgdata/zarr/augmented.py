"""The materialized augmented training set: one Zarr v3 group of kind "augmented" (docs/DESIGN.md §4).

Item j of the shard is item j of :class:`mgdata.augment.AugmentedView` over the same sources:
images and masks one chunk per sample in shard files of ``block`` samples, per-item columns
(the augmented grasp and the provenance: source shard, episode and index, variant), and the
root attribute ``count`` as the commit marker. :func:`mgdata.augment.materialize` writes it.
A shard made from episodes with depth (``has_depth``) also holds ``depth``: each item's raw depth
(m, 0 = no reading) under its variant (:func:`mgdata.augment.augment_depth`), of the view its image
shows (a positive's post view), which its root attribute ``depth_view: "sample"`` says; shards made
before carry the pre-grasp depth for every item, and :func:`has_sample_depth` tells them apart.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from mgdata.errors import DataError
from mgdata.episode.records import TrainingSample, provenance
from mgdata.zarr.episodes import ShardReader, ZarrShard
from mgdata.zarr.store import KIND, StoredChunks, get_array, has_checksums, has_post_depth, open_group

__all__ = ["AUGMENTED_KIND", "AUG_COLUMNS", "AUG_IMAGES", "SAMPLE_VIEW", "AugmentedShard", "has_sample_depth",
           "open_shard", "shard_kind"]

AUGMENTED_KIND = "augmented"
#: Per-sample columns of an augmented shard. u, v, angle: the augmented grasp (sub-pixel centre,
#: continuous angle); source_shard indexes attrs["sources"], object indexes attrs["objects"].
AUG_COLUMNS = {"u": "float64", "v": "float64", "angle": "float64", "label": "uint8", "source_episode_id": "int64",
               "source_shard": "int16", "source_index": "int64", "variant": "int16", "flip": "bool",
               "degrees": "float64", "object": "int32"}
#: The image arrays of an augmented shard: the augmented training rgb and mask (and ``depth`` with has_depth).
AUG_IMAGES = ("image", "mask")
#: ``depth_view`` of an augmented shard whose depth is each item's own view's.
SAMPLE_VIEW = "sample"


def has_sample_depth(attrs: dict) -> bool:
    """Whether a shard (episodes or augmented, by its root attributes) holds, for every sample, the depth
    of the view its training image shows: an episode shard its post_depth beside depth, an augmented
    one its ``depth_view``."""
    if attrs.get("kind") == AUGMENTED_KIND:
        return bool(attrs.get("has_depth")) and attrs.get("depth_view") == SAMPLE_VIEW
    return has_post_depth(attrs)


class AugmentedShard(ShardReader):
    """Read one materialized augmented shard: items [0, count) in the lazy view's order."""

    KIND = AUGMENTED_KIND

    def __init__(self, path_or_url: str | os.PathLike):
        super().__init__(path_or_url)
        attrs, group = self._attrs, self._group
        h, w = attrs["image_height"], attrs["image_width"]
        layout = {"image": ((h, w, 3), "uint8"), "mask": ((h, w), "bool"),
                  **({"depth": ((h, w), "float32")} if attrs.get("has_depth") else {}),
                  **{name: ((), dtype) for name, dtype in AUG_COLUMNS.items()}}
        self._arrays = {}
        for name, (sample, dtype) in layout.items():
            arr = get_array(group, name, self.path)
            if arr is None:
                raise DataError(f"{self.path}: array {name!r} is missing; not a complete augmented shard")
            if arr.shape[1:] != sample or arr.dtype != np.dtype(dtype):
                raise DataError(f"{self.path}: {name!r} is not a {dtype} array of {sample} per sample")
            if arr.shape[0] < self._count:
                raise DataError(f"{self.path}: array {name!r} holds {arr.shape[0]} samples but count is {self._count}")
            self._arrays[name] = arr
        # Columns have every chunk stored since the images carry checksums (both came in together);
        # before, zarr skipped all-zero column chunks (a one-source shard's source_shard, say).
        self.sparse = frozenset() if has_checksums(self._arrays["image"]) else frozenset(AUG_COLUMNS)
        self._stored = StoredChunks(self.path, self.sparse)

    @property
    def fields(self) -> tuple[str, ...]:
        return (*AUG_IMAGES, *(("depth",) if "depth" in self._arrays else ()), *AUG_COLUMNS)

    @property
    def block_size(self) -> int:
        return self._arrays["image"].shards[0]

    def block(self, start: int, stop: int, fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Items [start, stop) as one contiguous read per array (``fields``: which, default all)."""
        names = self._block_names(start, stop, fields)
        return {name: self.column(name)[start:stop] if name in AUG_COLUMNS else self._read(name, start, stop)
                for name in names}

    def column(self, name: str) -> np.ndarray:
        """One per-item column over [0, count), read whole once."""
        if name not in AUG_COLUMNS:
            raise DataError(f"{self.path}: {name!r} is not a column; columns are {', '.join(AUG_COLUMNS)}")
        if name not in self._columns:
            arr = self._read(name, 0, self._count)
            arr.flags.writeable = False
            self._columns[name] = arr
        return self._columns[name]

    def sample(self, j: int) -> TrainingSample:
        """Item j as the augmented training sample the lazy view gives for the same j."""
        j = int(j) + (self._count if int(j) < 0 else 0)
        d = self.block(j, j + 1)
        return TrainingSample(d["image"][0], d["mask"][0], float(d["u"][0]), float(d["v"][0]), float(d["angle"][0]),
                              int(d["label"][0]))

    def depth(self, j: int) -> np.ndarray | None:
        """Item j's raw depth (m, 0 = no reading) under its variant; None where the shard has no depth."""
        if "depth" not in self._arrays:
            return None
        j = int(j) + (self._count if int(j) < 0 else 0)
        return self.block(j, j + 1, ["depth"])["depth"][0]

    def provenance(self, j: int) -> dict:
        j = int(j) + (self._count if int(j) < 0 else 0)
        if not 0 <= j < self._count:
            raise IndexError(f"{self.path}: item {j} is outside [0, {self._count})")
        shard = self._attrs["sources"][int(self.column("source_shard")[j])]["shard"]
        return provenance(int(self.column("source_episode_id")[j]), shard, bool(self.column("flip")[j]),
                          float(self.column("degrees")[j]))

    def labels(self) -> np.ndarray:
        return self.column("label")

    def nbytes(self) -> tuple[int, int]:
        """(bytes stored, bytes uncompressed) of all arrays; their quotient is the compression ratio."""
        return sum(a.nbytes_stored() for a in self._arrays.values()), sum(a.nbytes for a in self._arrays.values())

    def object_ids(self) -> list[tuple[str, ...]]:
        keys = [tuple(ids) for ids in self._attrs["objects"]]
        return [keys[k] for k in self.column("object")]


def shard_kind(path_or_url: str | os.PathLike) -> str:
    """The ``kind`` root attribute of a metagrasp shard ("episodes" or "augmented")."""
    group = open_group(os.fspath(path_or_url), read_only=True)
    kind = None if group is None else group.attrs.get("kind")
    if kind not in (KIND, AUGMENTED_KIND):
        raise DataError(f"{os.fspath(path_or_url)}: not a metagrasp shard (no kind 'episodes' or 'augmented')")
    return kind


def open_shard(path_or_url: str | os.PathLike) -> ZarrShard | AugmentedShard:
    """An episode or augmented shard, whichever the store holds."""
    return AugmentedShard(path_or_url) if shard_kind(path_or_url) == AUGMENTED_KIND else ZarrShard(path_or_url)
