"""What the trainer takes from the shards (:func:`open_training_data`), on top of
:class:`mgmodel.loader.GraspDataset`:

- ``train``: batches of the training objects' label maps, shuffled by blocks per epoch
  (``set_epoch``), optionally augmented on the fly ("random": one of the 22 variants per sample
  and epoch; "all": every variant), balanced 8+8 if asked; uint8 images (4× fewer bytes through
  the worker queues; the trainer scales them on its device);
- ``val``: the held-out objects' label maps, unaugmented, in order;
- ``predict_samples``: held-out positives as unrotated training samples (what a robot's camera
  sees), for the 16-rotation check;
- ``info``: what a checkpoint records about its data.

The split is :func:`mgmodel.loader.split_by_object`: no validation sample shares an object with
a training sample (``split="target"``: no grasped object, for piles, whose scenes chain all
objects together). Validation reads episode shards: the given ones, or for augmented shards the
source shards their attributes name, so both kinds of input are validated on the same,
unaugmented, samples (where the sources are gone: all variants of the held-out objects, warned).

``image_size`` larger than the shards' pads every image (table grey; background class and weight)
to that square, centred, as the official release pads its 200² crop to 288²; smaller is refused
(cropping would cut grasps away).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from mgdata.errors import DataError
from mgdata.labels import BACKGROUND, TABLE_GREY, LabelConfig

AUGMENT = (False, "random", "all")


@dataclass
class TrainingData:
    train: torch.utils.data.IterableDataset
    val: torch.utils.data.IterableDataset
    image_size: int  # the network's input side, after any padding
    pad: tuple[int, int]  # (top, left) of the shards' images inside the padded input
    info: dict
    _raw: object  # AugmentedView of identity variants, or the augmented shards
    _raw_index: np.ndarray  # raw indices of the held-out positives

    def predict_samples(self, n: int, seed: int = 0) -> list:
        """``n`` held-out positives (a fixed choice per seed), unrotated, padded like the inputs."""
        if n <= 0 or not len(self._raw_index):
            return []
        chosen = np.sort(np.random.default_rng([seed, 2]).permutation(self._raw_index)[:n])
        return [pad_sample(self._raw_sample(int(j)), self.image_size, self.pad) for j in chosen]

    def _raw_sample(self, j: int):
        raw = self._raw
        if isinstance(raw, list):  # augmented shards
            k = int(np.searchsorted(np.cumsum([len(s) for s in raw]), j, side="right"))
            return raw[k].sample(j - sum(len(s) for s in raw[:k]))
        return raw[j]

    def batch_to(self, items: dict, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(image float [0, 1], cls int64, weight float32) on ``device``, padded to ``image_size``."""
        x = items["image"].to(device, non_blocking=True)
        x = x.float().div_(255) if x.dtype == torch.uint8 else x.float()
        cls = items["cls"].to(device, non_blocking=True).long()
        weight = items["weight"].to(device, non_blocking=True).float()
        h, w = cls.shape[-2:]
        if (h, w) != (self.image_size, self.image_size):
            top, left = self.pad
            pads = (left, self.image_size - w - left, top, self.image_size - h - top)
            grey = torch.tensor(TABLE_GREY, dtype=x.dtype, device=device).view(1, 3, 1, 1) / 255
            x = F.pad(x - grey, pads) + grey
            cls = F.pad(cls, pads, value=BACKGROUND)
            weight = F.pad(weight, pads, value=LabelConfig().w_bg)
        return x, cls, weight


def pad_image(rgb: np.ndarray, size: int, pad: tuple[int, int]) -> np.ndarray:
    """An H×W×3 image at (top, left) = ``pad`` on a ``size``² table-grey canvas."""
    h, w = rgb.shape[:2]
    top, left = pad
    out = np.empty((size, size, 3), np.uint8)
    out[:] = TABLE_GREY
    out[top:top + h, left:left + w] = rgb
    return out


def pad_sample(s, size: int, pad: tuple[int, int]):
    """A TrainingSample padded as :func:`pad_image` (the identity when it fits already)."""
    from mgdata.records import TrainingSample

    h, w = s.mask.shape
    if (h, w) == (size, size):
        return s
    top, left = pad
    rgb = pad_image(s.rgb, size, pad)
    mask = np.zeros((size, size), bool)
    mask[top:top + h, left:left + w] = s.mask
    return TrainingSample(rgb, mask, s.u + left, s.v + top, s.angle, s.label)


def open_training_data(paths, val_fraction: float = 0.15, seed: int = 0, augment=False, batch: int = 8,
                       balanced: bool = False, image_size: int | None = None, split: str = "scene") -> TrainingData:
    """The train/val datasets of ``paths`` (episode or augmented shards, one kind), split by object.

    Validation reads episode shards: ``paths`` themselves, or the source shards an augmented
    shard names in its attributes. Where those are gone, all 22 variants of the held-out objects
    are validated instead (22x slower, same objects), with a warning.
    """
    import warnings

    from mgdata.augment import AugmentedView, open_shard, shard_kind
    from mgmodel.loader import GraspDataset, object_mask, split_by_object

    paths = [os.fspath(p) for p in paths]
    if augment not in AUGMENT:
        raise DataError(f"augment: {augment!r} is not one of none, random, all")
    kinds = {shard_kind(p) for p in paths}
    if len(kinds) > 1:
        raise DataError(f"data: the shards mix kinds {sorted(kinds)}; train from episode or augmented shards, not both")
    kind = kinds.pop()
    if kind == "augmented" and augment:
        raise DataError("data: augmented shards are augmented already; leave out --augment")
    shards = [open_shard(p) for p in paths]
    objects = [ids for s in shards for ids in s.object_ids()]
    train_objects, val_objects = split_by_object(objects, val_fraction, seed, split)
    if not train_objects or not val_objects:
        n = len(train_objects) + len(val_objects)
        hint = (f"their {n} objects share scenes so that all form one group: hold out grasped objects with "
                "--split target" if n > 1 and split == "scene" else f"the shards have {n}")
        raise DataError(f"data: a held-out object split needs at least two objects (or scenes); {hint}")
    episode_paths = paths if kind == "episodes" else _sources(shards)
    if episode_paths is None:
        warnings.warn("data: the augmented shards' source episode shards are not reachable; validating on all "
                      "variants of the held-out objects", stacklevel=2)
        raw = shards
        identity = np.concatenate([~s.column("flip") & (s.column("degrees") == 0) for s in shards])
        raw_labels = np.concatenate([s.labels() for s in shards])
        raw_index = np.flatnonzero(identity & object_mask(objects, val_objects, split) & (raw_labels == 1))
        val_paths = paths
    else:
        raw = AugmentedView(episode_paths, variants=[(False, 0)])
        raw_index = np.flatnonzero(object_mask(raw.object_ids(), val_objects, split) & (raw.labels() == 1))
        val_paths = episode_paths
    train = GraspDataset(paths, augment=augment, seed=seed, batch_size=batch, balanced=balanced, drop_last=True,
                         image_dtype="uint8", objects=train_objects, split=split)
    val = GraspDataset(val_paths, shuffle=False, batch_size=batch, image_dtype="uint8", objects=val_objects,
                       split=split)
    h, w = train.height, train.width
    size = image_size or max(h, w)
    if size < max(h, w):
        raise DataError(f"image_size: {size} is smaller than the shards' {w}x{h} images; only padding is supported")
    if train.num_samples < batch:
        raise DataError(f"data: {train.num_samples} training items, fewer than one batch of {batch}")
    if val.num_samples == 0:
        raise DataError("data: the held-out objects have no samples")
    versions = sorted({s.attrs["schema_version"] for s in shards})
    info = {"shards": paths, "kind": kind, "schema": shards[0].attrs["schema"],
            "schema_version": versions[0] if len(versions) == 1 else versions, "image_size": [h, w],
            "input_size": size, "augment": augment or "none", "validation_shards": val_paths, "split": split,
            "train_objects": sorted(train_objects), "val_objects": sorted(val_objects),
            "train_items": int(train.num_samples), "val_items": int(val.num_samples),
            "val_positives_checked_by_rotation": int(len(raw_index))}
    pad = ((size - h) // 2, (size - w) // 2)
    return TrainingData(train, val, size, pad, info, raw, raw_index)


def _sources(shards) -> list[str] | None:
    """The episode shards the augmented ``shards`` were made from, if all are still readable."""
    from mgdata.zarr import ZarrShard

    seen = []
    for s in shards:
        for src in s.attrs.get("sources", []):
            if src["path"] not in seen:
                seen.append(src["path"])
    try:
        for p in seen:
            ZarrShard(p)
    except DataError:
        return None
    return seen or None
