"""What the trainer takes from the shards: :func:`open_training_data` and its :class:`TrainingData`.

``train`` batches of the training objects (uint8 images, optionally augmented and balanced),
``val`` the held-out objects' label maps, unaugmented, in order (split by
:func:`mgdata.datasets.splits.split_by_object`), ``predict_samples`` held-out positives as unrotated
training samples for the 16-rotation check, and ``info`` for the checkpoint. :func:`resolve_shards`
turns ``--data`` into shard paths, refusing what is not a shard with its fix.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mgdata.augment import AUGMENTED_KIND, AugmentedView, open_shard, shard_kind
from mgdata.datasets.dataset import MANIFEST, iter_inputs
from mgdata.errors import DataError
from mgdata.formats import ZARR_SHARDS, formats
from mgdata.episode.labels import BACKGROUND, LabelConfig
from mgdata.files.outputs import is_url
from mgdata.datasets.sampler import AUGMENT_MODES
from mgdata.datasets.splits import object_mask, split_by_object
from mgdata.zarr import ZarrShard

from mgmodel.choices import INPUTS
from mgmodel.depth import compose, fill_values, pad_depth
from mgmodel.loader.batches import BIG_FIELDS, expand
from mgmodel.loader.dataset import GraspDataset
from mgmodel.loader.frame import crop_batch, pad_sample

__all__ = ["COLLECTION_FILE", "TrainingData", "open_training_data", "resolve_shards"]


@dataclass
class TrainingData:
    """The trainer's datasets (:func:`open_training_data`) and how to put their batches on a device."""

    train: GraspDataset
    val: GraspDataset
    image_size: int  # the network's input side, after any padding
    pad: tuple[int, int]  # (top, left) of the shards' images inside the padded input
    info: dict
    _raw: object  # AugmentedView of identity variants, or the augmented shards
    _raw_index: np.ndarray  # raw indices of the held-out positives
    input: str = "rgb"  # what the network sees (mgmodel.depth)

    def _predict_chosen(self, n: int, seed: int) -> np.ndarray:
        """Raw indices of the ``n`` held-out positives :meth:`predict_samples` takes for ``seed``, in order."""
        if n <= 0 or not len(self._raw_index):
            return np.zeros(0, np.int64)
        return np.sort(np.random.default_rng([seed, 2]).permutation(self._raw_index)[:n])

    def predict_samples(self, n: int, seed: int = 0) -> list:
        """``n`` held-out positives (a fixed choice per seed), unrotated, padded like the inputs."""
        return [pad_sample(self._raw_sample(int(j)), self.image_size, self.pad) for j in self._predict_chosen(n, seed)]

    def predict_inputs(self, n: int, seed: int = 0) -> list[tuple]:
        """:meth:`predict_samples` with each sample's raw depth of its own view (m, 0 = no reading; padded as
        table), or None beside each when the network sees colour only."""
        chosen = self._predict_chosen(n, seed)
        samples = [pad_sample(self._raw_sample(int(j)), self.image_size, self.pad) for j in chosen]
        if self.input == "rgb":
            return [(s, None) for s in samples]
        return [(s, pad_depth(self._raw_depth(int(j)), self.image_size, self.pad)) for s, j in zip(samples, chosen)]

    def _raw_depth(self, j: int) -> np.ndarray:
        raw = self._raw
        if isinstance(raw, list):  # augmented shards
            k = int(np.searchsorted(np.cumsum([len(s) for s in raw]), j, side="right"))
            return raw[k].depth(j - sum(len(s) for s in raw[:k]))
        return raw.depth(j)

    def _raw_sample(self, j: int):
        raw = self._raw
        if isinstance(raw, list):  # augmented shards
            k = int(np.searchsorted(np.cumsum([len(s) for s in raw]), j, side="right"))
            return raw[k].sample(j - sum(len(s) for s in raw[:k]))
        return raw[j]

    def batch_to(self, items: dict, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(network input, cls int64, weight float32) on ``device`` (:func:`expand`), padded to ``image_size``;
        the input is the image float in [0, 1] and/or the heights (m), as ``input`` says
        (:func:`mgmodel.depth.compose`)."""
        whole = expand({k: items[k] for k in BIG_FIELDS if k in items}, device=device)
        x = compose(whole["image"], whole.get("depth"), self.input)
        cls, weight = whole["cls"], whole["weight"]
        h, w = cls.shape[-2:]
        if (h, w) != (self.image_size, self.image_size):
            top, left = self.pad
            pads = (left, self.image_size - w - left, top, self.image_size - h - top)
            fill = torch.tensor(fill_values(self.input), dtype=x.dtype, device=device).view(1, -1, 1, 1)
            x = F.pad(x - fill, pads) + fill
            cls = F.pad(cls, pads, value=BACKGROUND)
            weight = F.pad(weight, pads, value=LabelConfig().w_bg)
        return x, cls, weight

    def crop_to(self, items: dict, x: torch.Tensor, cls: torch.Tensor, weight: torch.Tensor,
                size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:func:`crop_batch` of a :meth:`batch_to` batch around its grasp centres (shifted by the padding),
        the window's background pixels weighted up by whole/window area: they stand for the whole
        image's background, whose summed weight would otherwise shrink against the segment's
        (measured: without it a third of the picks on KIT scans landed on the table)."""
        centre = items["centre"] + torch.tensor([self.pad[1], self.pad[0]])
        whole = cls.shape[-2] * cls.shape[-1]
        x, cls, weight = crop_batch(x, cls, weight, centre, size)
        ratio = whole / (cls.shape[-2] * cls.shape[-1])
        return x, cls, torch.where(cls == BACKGROUND, weight * ratio, weight)


#: The run record ``metagrasp collect`` writes beside its ``shard-*.zarr`` (read by :mod:`mgdata.datasets.dataset`).
COLLECTION_FILE = MANIFEST


def _recording(path: Path):
    """The registered format other than Zarr shards that the file ``path`` holds (by content, or by its
    format's suffix), None for none: a recording to convert before training."""
    for fmt in formats():
        if fmt.name != ZARR_SHARDS.name and ((fmt.suffix and path.name.lower().endswith(fmt.suffix))
                                              or fmt.sniff(str(path))):
            return fmt
    return None


def resolve_shards(paths) -> list[str]:
    """``--data`` as shard paths: a collection folder stands for its shards, in order, once
    :mod:`mgdata.datasets.dataset` checked its manifest; an unexpanded glob for its matches; whatever else
    is not a shard is refused with its fix (an MCAP log, a missing path, a folder of shards).
    Other paths and URLs pass unchanged, for the shard reader to judge."""
    out = []
    for collection, files in iter_inputs(paths, kind="zarr"):
        if collection is not None:
            if not collection.shards:
                raise DataError(f"{collection.path}: a collection folder without shards (no shard-*.zarr); "
                                f"collect into it first")
            out.extend(files)
            continue
        for p in files:
            path = Path(p)
            if is_url(p) or (path / "zarr.json").is_file():
                out.append(p)
            elif not path.exists():
                raise DataError(f"{p}: no such file or folder; --data takes the Zarr shards that metagrasp collect "
                                f"or convert write (or a collection folder)")
            elif path.is_file() and (fmt := _recording(path)) is not None:
                raise DataError(f"{p}: a recording in format {fmt.name!r}; training reads Zarr shards: run "
                                f"`metagrasp convert {p} {path.with_suffix('.zarr')}` and train on that shard")
            elif path.is_dir() and (stores := sorted(q.name for q in path.glob("*.zarr") if q.is_dir())):
                raise DataError(f"{p}: a folder of {len(stores)} Zarr store(s) ({', '.join(stores[:3])}"
                                f"{', …' if len(stores) > 3 else ''}), not a shard; pass them: --data {p}/*.zarr")
            else:
                out.append(p)
    return out


def open_training_data(paths, val_fraction: float = 0.15, seed: int = 0, augment=False, batch: int = 8,
                       balanced: bool = False, image_size: int | None = None, split: str = "scene",
                       input: str = "rgb") -> TrainingData:
    """The train/val datasets of ``paths`` (episode or augmented shards, one kind), split by object.

    Validation reads episode shards: ``paths`` themselves, or the source shards an augmented
    shard names in its attributes. Where those are gone, all 22 variants of the held-out objects
    are validated instead (22x slower, same objects), with a warning. A collection folder stands
    for its shards (:func:`resolve_shards`). ``input`` "rgbd" or "depth" reads each item's depth too
    (:class:`GraspDataset` ``depth``) and refuses, naming it, a shard without depth.
    """
    paths = resolve_shards(paths)
    if augment not in (*AUGMENT_MODES, "flip"):
        raise DataError(f"augment: {augment!r} is not one of none, random, flip, all")
    kinds = {shard_kind(p) for p in paths}
    if len(kinds) > 1:
        raise DataError(f"data: the shards mix kinds {sorted(kinds)}; train from episode or augmented shards, not both")
    kind = kinds.pop()
    if kind == AUGMENTED_KIND and augment:
        raise DataError("data: augmented shards are augmented already; leave out --augment")
    shards = [open_shard(p) for p in paths]
    objects = [ids for s in shards for ids in s.object_ids()]
    train_objects, val_objects = split_by_object(objects, val_fraction, seed, split)
    if not train_objects or not val_objects:
        n = len(train_objects) + len(val_objects)
        hint = (f"their {n} objects share scenes so that all form one group: hold out grasped objects with "
                "--split target" if n > 1 and split == "scene" else f"the shards have {n}")
        raise DataError(f"data: a held-out object split needs at least two objects (or scenes); {hint}")
    n = len(train_objects) + len(val_objects)
    if split == "scene" and val_fraction < 0.5 and len(val_objects) > n / 2:
        raise DataError(f"data: the held-out object split put {len(val_objects)} of {n} objects in validation "
                        f"(asked {val_fraction:g}): scenes that share objects (piles) chain them into one group; "
                        "hold out grasped objects with --split target")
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
    if input not in INPUTS:
        raise DataError(f"input: {input!r} is not one of {', '.join(INPUTS)}")
    depth = input != "rgb"
    train = GraspDataset(paths, augment=augment, seed=seed, batch_size=batch, balanced=balanced, drop_last=True,
                         image_dtype="uint8", objects=train_objects, split=split, depth=depth)
    val = GraspDataset(val_paths, shuffle=False, batch_size=batch, image_dtype="uint8", objects=val_objects,
                       split=split, depth=depth)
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
    return TrainingData(train, val, size, pad, info, raw, raw_index, input)


def _sources(shards) -> list[str] | None:
    """The episode shards the augmented ``shards`` were made from, if all are still readable."""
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
