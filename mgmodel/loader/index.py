"""What a :class:`~mgmodel.loader.GraspDataset` knows of its shards before it reads an image.

:class:`ShardIndex` holds the per-sample columns (label, episode id, objects, which samples are
kept), where each shard's samples start and its block size, read once in the constructing process;
which items an epoch holds, and in what order, is numpy index math over them (:mod:`mgdata.datasets.sampler`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from mgdata.datasets import sampler
from mgdata.augment import AUGMENTED_KIND, AugmentedShard, AugmentedView, open_shard
from mgdata.errors import DataError
from mgdata.datasets.splits import object_mask
from mgdata.zarr.augmented import has_sample_depth

__all__ = ["ShardIndex", "require_depth"]


def require_depth(paths: Sequence[str]) -> None:
    """Refuse, naming it, the first shard that carries no depth images, or not each sample's own view's:
    a shard recorded before episode v1.5 holds only the pre-grasp depth, where a positive's image shows
    the object after the correction, so pairing them would teach the network two poses at once."""
    for p in paths:
        attrs = open_shard(p).attrs
        if not attrs.get("has_depth"):
            raise DataError(f"{p}: the shard carries no depth images (has_depth false), and the network's input "
                            f"needs depth; collect with depth, or train with --input rgb")
        if not has_sample_depth(attrs):
            fix = ("re-run `metagrasp augment` on episode shards that have it" if attrs.get("kind") == AUGMENTED_KIND
                   else "re-collect it: `metagrasp migrate` cannot recover that view")
            raise DataError(f"{p}: the shard's depth is the pre-grasp view's only, not the post view a positive's "
                            f"image shows (made before episode v1.5); {fix}, or train with --input rgb")


@dataclass
class ShardIndex:
    """Per-sample columns of one kind of shards. ``view`` (episode shards): the lazy augmented view
    whose table and variants the items come from; ``flip``/``degrees`` (augmented shards): each item's variant."""

    kind: str
    view: AugmentedView | None
    variants: tuple
    objects: tuple[tuple[str, ...], ...]
    starts: np.ndarray  # shard k holds global samples [starts[k], starts[k + 1])
    blocks: tuple[int, ...]
    keep: np.ndarray
    label: np.ndarray
    episode_id: np.ndarray
    height: int
    width: int
    flip: np.ndarray | None = None
    degrees: np.ndarray | None = None

    @classmethod
    def episodes(cls, paths: Sequence[str], variants, augment) -> "ShardIndex":
        view = AugmentedView(list(paths), variants)
        t = view.table
        keep = t.trainable.copy()
        if augment == "random":
            keep &= view.inside.any(1)  # a sample no variant keeps in the image has nothing to draw
        return cls("episodes", view, view.variants, t.objects, t.starts, t.blocks, keep, t.label, t.episode_id,
                   t.height, t.width)

    @classmethod
    def augmented(cls, paths: Sequence[str]) -> "ShardIndex":
        shards = [AugmentedShard(p) for p in paths]
        sizes = {(s.attrs["image_height"], s.attrs["image_width"]) for s in shards}
        if len(sizes) > 1:
            raise DataError(f"GraspDataset: shards mix image sizes {sorted(sizes)}")
        cat = {name: np.concatenate([s.column(name) for s in shards])
               for name in ("label", "source_episode_id", "flip", "degrees")}
        h, w = sizes.pop()
        return cls(AUGMENTED_KIND, None, (), tuple(ids for s in shards for ids in s.object_ids()),
                   np.cumsum([0, *(len(s) for s in shards)]), tuple(s.block_size for s in shards),
                   np.ones(len(cat["label"]), bool), cat["label"], cat["source_episode_id"], h, w, cat["flip"],
                   cat["degrees"])

    def restrict(self, objects: Iterable[str], split: str) -> None:
        """Keep only the samples whose objects are all in ``objects`` (:func:`mgdata.datasets.splits.object_mask`)."""
        self.keep &= object_mask(self.objects, objects, split)

    def items(self, unit, augment, choice) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(index, position in the block, variant or −1) of the items of block ``unit`` = (shard, start, stop)."""
        k, a, b = unit
        ga, gb = int(self.starts[k]) + a, int(self.starts[k]) + b
        if augment == "all":
            return sampler.block_items(ga, gb, self.keep, self.view.source, self.view.variant)
        return sampler.block_items(ga, gb, self.keep, choice=choice if augment == "random" else None)

    def units(self, augment) -> list[tuple[int, int, int]]:
        """(shard, start, stop) of every block that holds a kept sample (and, for "all", an item)."""
        blocks = sampler.block_ranges(np.diff(self.starts), self.blocks)
        return [unit for unit in blocks if len(self.items(unit, augment, None)[0])]

    def num_samples(self, augment) -> int:
        """Items in one epoch, before batching."""
        if augment == "all":
            return int(self.keep[self.view.source].sum())
        return int(self.keep.sum())

    def labels_of(self, unit, pos: np.ndarray, index: np.ndarray) -> np.ndarray:
        """The labels of a block's items (by position in the block for episodes, by index for augmented)."""
        k, a, _ = unit
        return self.label[int(self.starts[k]) + a + pos] if self.kind == "episodes" else self.label[index]
