"""Held-out object splits: which objects validate, so that no validation sample shares an object with training.

``split="scene"`` looks at every object of a sample's scene, ``split="target"`` at the grasped
object alone (the first id an episode lists), for piles whose scenes chain all objects together.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence

import numpy as np

from mgdata.errors import DataError

__all__ = ["SPLITS", "object_ids_of", "object_mask", "split_by_object", "split_keys"]

SPLITS = ("scene", "target")  # what a held-out object split looks at


def object_ids_of(dataset) -> list[tuple[str, ...]]:
    """Per sample, its scene's object ids: from ``object_ids()``, from shard paths, or given as tuples."""
    if hasattr(dataset, "object_ids"):
        return list(dataset.object_ids())
    if isinstance(dataset, (str, os.PathLike)):
        dataset = [dataset]
    items = list(dataset)
    if items and isinstance(items[0], (str, os.PathLike)):
        from mgdata.augment import open_shard  # zarr, on first use: the CLIs import SPLITS from here

        return [ids for p in items for ids in open_shard(p).object_ids()]
    return [tuple(ids) for ids in items]


def split_keys(object_ids: Sequence[tuple[str, ...]], split: str = "scene") -> list[tuple[str, ...]]:
    """The ids a split looks at per sample: the whole scene's, or (``"target"``) only the grasped
    object's, which every episode lists first."""
    if split not in SPLITS:
        raise DataError(f"split: {split!r} is not one of {', '.join(SPLITS)}")
    return [tuple(ids) for ids in object_ids] if split == "scene" else [tuple(ids[:1]) for ids in object_ids]


def split_by_object(dataset, val_fraction: float, seed: int = 0,
                    split: str = "scene") -> tuple[frozenset[str], frozenset[str]]:
    """(train object ids, validation object ids): a seeded split of the objects, not of the samples.

    ``dataset`` is anything with ``object_ids()`` (GraspDataset, AugmentedView, Dataset, shards),
    shard paths, or per-sample id tuples. ``split="scene"``: objects that share a scene go to the
    same side, so no object is ever on both. Piles of many objects chain nearly every object into
    one scene group; ``split="target"`` splits by the grasped object alone — a held-out object is
    then never grasped in training but may lie beside a grasped one. About ``val_fraction`` of the
    objects go to validation (at least one and not all, when 0 < val_fraction < 1 and the scenes
    allow); the result depends only on the set of objects and the seed, not on the order of the
    samples.
    """
    if not (isinstance(val_fraction, (int, float)) and 0 <= val_fraction <= 1):
        raise DataError(f"split_by_object: val_fraction {val_fraction!r} must be in [0, 1]")
    parent: dict[str, str] = {}

    def find(x: str) -> str:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for ids in split_keys(object_ids_of(dataset), split):
        for x in ids:
            parent.setdefault(x, x)
        for x in ids[1:]:
            parent[find(x)] = find(ids[0])
    groups: dict[str, list[str]] = {}
    for x in parent:
        groups.setdefault(find(x), []).append(x)
    groups_sorted = sorted(tuple(sorted(g)) for g in groups.values())
    n = len(parent)
    target = round(val_fraction * n)
    if 0 < val_fraction < 1 and len(groups_sorted) > 1:
        target = max(target, 1)
    val: set[str] = set()
    order = np.random.default_rng(seed).permutation(len(groups_sorted))
    for taken, g in enumerate(order):
        if len(val) >= target or (val_fraction < 1 and taken == len(order) - 1 and val):
            break
        val.update(groups_sorted[g])
    return frozenset(parent.keys() - val), frozenset(val)


def object_mask(object_ids: Sequence[tuple[str, ...]], allowed: Iterable[str], split: str = "scene") -> np.ndarray:
    """Per sample: True when every object of its scene (``split="target"``: the grasped object) is
    in ``allowed`` (e.g. one side of a split)."""
    allowed = frozenset(allowed)
    return np.array([bool(ids) and all(x in allowed for x in ids) for ids in split_keys(object_ids, split)], bool)
