"""From a block of a shard to label maps: read the block's images whole, then per item the
training sample (augmented on the fly for episode shards) and its label map (:mod:`mgdata.labels`)."""

from __future__ import annotations

import numpy as np

from mgdata.augment import augment, read_training
from mgdata.labels import LabelConfig, LabeledSample, label_map
from mgdata.records import TrainingSample

from mgmodel.loader.index import ShardIndex

__all__ = ["labeled_sample", "read_block"]


def read_block(index: ShardIndex, shard, unit) -> dict[str, np.ndarray]:
    """The images (and, for augmented shards, the grasps) of block ``unit`` = (shard, start, stop), one read each."""
    k, a, b = unit
    if index.kind == "episodes":
        ga = int(index.starts[k]) + a
        rgb, mask = read_training(shard, a, b, index.label[ga:ga + b - a])
        return {"rgb": rgb, "mask": mask}
    d = shard.block(a, b, ("image", "mask", "u", "v", "angle", "label"))
    return {"rgb": d["image"], "mask": d["mask"], "u": d["u"], "v": d["v"], "angle": d["angle"], "label": d["label"]}


def labeled_sample(index: ShardIndex, unit, data: dict, pos: int, item: int, var: int,
                   label_config: LabelConfig) -> tuple[LabeledSample, tuple]:
    """Item ``item`` (at ``pos`` of its block's ``data``; ``var``: its variant, −1 none) as a label map and
    its provenance tuple (:data:`mgmodel.loader.batches.META_FIELDS`)."""
    k, a, _ = unit
    if index.kind == "episodes":
        g = int(index.starts[k]) + a + pos
        s = index.view.table.sample(g, data["rgb"][pos], data["mask"][pos])
        flip, degrees = index.variants[var] if var >= 0 else (False, 0)
        if var >= 0:
            s = augment(s, flip, degrees)
    else:
        g = item
        s = TrainingSample(data["rgb"][pos], data["mask"][pos], float(data["u"][pos]), float(data["v"][pos]),
                           float(data["angle"][pos]), int(data["label"][pos]))
        flip, degrees = bool(index.flip[g]), float(index.degrees[g])
    lab = label_map(s.rgb, s.mask, s.u, s.v, s.angle, s.label, label_config)
    return lab, (item, int(index.episode_id[g]), flip, float(degrees), s.angle, s.label)
