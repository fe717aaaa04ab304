"""The tensor layout of the loader's items and batches, and how they cross from a worker process.

An item (or a batch, stacked along a first dimension) is a dict of tensors (:mod:`mgmodel.loader`):
the big fields (image, cls, weight, and depth — float32 heights in m — where the dataset reads
depth) as tensors of their own, in shared memory inside a worker; the small per-sample rest packed
into one bytes object (:class:`Packed`). :func:`expand` makes a compact batch (uint8 image, uint8
cls, no weight) whole on the training device.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from mgdata.episode.labels import LabelConfig, LabeledSample

__all__ = ["BIG_FIELDS", "META_FIELDS", "Packed", "expand", "labeled_batch", "labeled_item"]

#: The per-sample provenance tuple a dataset hands with each label map, in this order.
META_FIELDS = ("index", "episode_id", "flip", "degrees", "angle", "label")
#: Fields that cross processes as tensors of their own; the small per-sample rest travels packed.
BIG_FIELDS = ("image", "cls", "weight", "depth")


def _image(lab: LabeledSample, out: np.ndarray) -> None:
    """HWC uint8 → CHW into ``out`` (float32 in [0, 1] or uint8)."""
    chw = lab.image.transpose(2, 0, 1)
    if out.dtype == np.uint8:
        out[...] = chw
    else:
        np.divide(chw, np.float32(255), out=out)


def labeled_item(lab: LabeledSample, meta: tuple, image_dtype: str = "float32", targets: str = "full",
                 depth: np.ndarray | None = None) -> "Packed":
    """One label map (and its aligned heights) as the dict of tensors of :mod:`mgmodel.loader`'s docstring."""
    h, w = lab.cls.shape
    image = np.empty((3, h, w), np.uint8 if image_dtype == "uint8" else np.float32)
    _image(lab, image)
    index, episode_id, flip, degrees, angle, label = meta
    big = {"image": torch.from_numpy(image), "cls": torch.from_numpy(lab.cls)} if targets == "compact" else \
        {"image": torch.from_numpy(image), "cls": torch.from_numpy(lab.cls.astype(np.int64)),
         "weight": torch.from_numpy(lab.weight)}
    if depth is not None:
        big["depth"] = torch.from_numpy(np.ascontiguousarray(depth, np.float32))
    return Packed(**big, **{"label": torch.tensor(label, dtype=torch.int64),
            "centre": torch.tensor(lab.centre, dtype=torch.int64),
            "residual": torch.tensor(lab.residual, dtype=torch.float64),
            "clipped": torch.tensor(lab.clipped, dtype=torch.int64),
            "angle": torch.tensor(angle, dtype=torch.float64), "index": torch.tensor(index, dtype=torch.int64),
            "episode_id": torch.tensor(episode_id, dtype=torch.int64), "flip": torch.tensor(flip),
            "degrees": torch.tensor(degrees, dtype=torch.float64)})


def _empty(shape: tuple[int, ...], dtype, shared: bool):
    """A tensor, in shared memory when ``shared`` (as default_collate does in a worker: no copy later)."""
    if not shared:
        return torch.empty(shape, dtype=dtype)
    elem = torch.empty(0, dtype=dtype)
    storage = elem._typed_storage()._new_shared(math.prod(shape), device=elem.device)
    return elem.new(storage).resize_(*shape)


def labeled_batch(labs: Sequence[LabeledSample], metas: Sequence[tuple], image_dtype: str = "float32",
                  targets: str = "full", shared: bool = False, depths: Sequence[np.ndarray] | None = None) -> "Packed":
    """Label maps (and their aligned heights) stacked into one batch, each big field allocated once and
    filled in place."""
    n, (h, w) = len(labs), labs[0].cls.shape
    compact = targets == "compact"
    out = Packed(image=_empty((n, 3, h, w), torch.uint8 if image_dtype == "uint8" else torch.float32, shared),
                 cls=_empty((n, h, w), torch.uint8 if compact else torch.int64, shared))
    if not compact:
        out["weight"] = _empty((n, h, w), torch.float32, shared)
    if depths is not None:
        out["depth"] = _empty((n, h, w), torch.float32, shared)
        heights = out["depth"].numpy()
        for b, d in enumerate(depths):
            heights[b] = d
    image, cls = out["image"].numpy(), out["cls"].numpy()
    weight = None if compact else out["weight"].numpy()
    for b, lab in enumerate(labs):
        _image(lab, image[b])
        cls[b] = lab.cls
        if weight is not None:
            weight[b] = lab.weight
    cols = dict(zip(META_FIELDS, zip(*metas)))
    out.update(label=torch.tensor(cols["label"], dtype=torch.int64),
               centre=torch.tensor([lab.centre for lab in labs], dtype=torch.int64),
               residual=torch.tensor([lab.residual for lab in labs], dtype=torch.float64),
               clipped=torch.tensor([lab.clipped for lab in labs], dtype=torch.int64),
               angle=torch.tensor(cols["angle"], dtype=torch.float64),
               index=torch.tensor(cols["index"], dtype=torch.int64),
               episode_id=torch.tensor(cols["episode_id"], dtype=torch.int64),
               flip=torch.tensor(cols["flip"], dtype=torch.bool),
               degrees=torch.tensor(cols["degrees"], dtype=torch.float64))
    return out


class Packed(dict):
    """An item or batch dict whose small fields cross a process boundary packed into one bytes object.

    From a DataLoader worker, every tensor costs a shared-memory file and a file descriptor (≈ 0.3 ms
    a tensor, measured here), and a sample has nine small fields beside its two or three images.
    """

    def __copy__(self) -> "Packed":
        return Packed(self)

    def __reduce__(self):
        small = [(k, v.contiguous().numpy()) for k, v in self.items() if k not in BIG_FIELDS]
        spec = [(k, a.dtype.str, a.shape) for k, a in small]
        return _unpack, ({k: v for k, v in self.items() if k in BIG_FIELDS},
                         b"".join(a.tobytes() for _, a in small), spec)


def _unpack(big: dict, packed: bytes, spec: list) -> Packed:
    out, offset = Packed(big), 0
    for name, dtype, shape in spec:
        dt = np.dtype(dtype)
        size = dt.itemsize * math.prod(shape)
        out[name] = torch.from_numpy(np.frombuffer(packed, dt, math.prod(shape), offset).reshape(shape).copy())
        offset += size
    return out


def expand(batch: dict, label_config: LabelConfig = LabelConfig(), device=None) -> dict:
    """A batch of ``targets="compact"`` (uint8 cls, no weight) or uint8 images made whole on ``device``:
    image float32 in [0, 1], cls int64 and weight float32 from ``label_config``'s class weights."""
    out = {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    if out["image"].dtype == torch.uint8:
        out["image"] = out["image"].float().div_(255)
    if out["cls"].dtype == torch.uint8:
        table = torch.from_numpy(label_config.weight_table()).to(out["cls"].device)
        out["weight"] = table[out["cls"].long()]
        out["cls"] = out["cls"].long()
    return out
