"""From a block of a shard to label maps: read the block's images whole, then per item the
training sample (augmented on the fly for episode shards) and its label map (:mod:`mgdata.episode.labels`).

With ``depth`` the block's depth images come too, each of the view its image shows (a positive's
post view: :func:`mgdata.augment.view.read_training_depth`): an item's raw depth goes through its variant
(:func:`mgdata.augment.augment_depth`: nearest, holes stay holes), then :func:`mgmodel.depth.height_image`
(the one preprocessing inference uses too), then the label map's own rotation (:func:`align`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from mgdata.augment import augment, augment_depth, read_training
from mgdata.augment.view import read_training_depth
from mgdata.episode.labels import LabelConfig, LabeledSample, label_map, snap
from mgdata.episode.records import ANGLE_STEP, TrainingSample

from mgmodel.depth import height_image
from mgmodel.loader.index import ShardIndex

__all__ = ["align", "labeled_sample", "read_block"]


def read_block(index: ShardIndex, shard, unit, depth: bool = False) -> dict[str, np.ndarray]:
    """The images (and, for augmented shards, the grasps) of block ``unit`` = (shard, start, stop), one read each."""
    k, a, b = unit
    if index.kind == "episodes":
        ga = int(index.starts[k]) + a
        label = index.label[ga:ga + b - a]
        rgb, mask = read_training(shard, a, b, label)
        out = {"rgb": rgb, "mask": mask}
        if depth:
            out["depth"] = read_training_depth(shard, a, b, label)
    else:
        d = shard.block(a, b, ("image", "mask", "u", "v", "angle", "label", *(["depth"] if depth else [])))
        out = {"rgb": d["image"], "mask": d["mask"], "u": d["u"], "v": d["v"], "angle": d["angle"],
               "label": d["label"], **({"depth": d["depth"]} if depth else {})}
    return out


def align(heights: np.ndarray, u: float, v: float, angle: float, cfg: LabelConfig) -> np.ndarray:
    """``heights`` turned as :func:`mgdata.episode.labels.label_map` turns the sample's image (closing direction
    horizontal, centre on a whole pixel); the area rotated in is table, height 0."""
    turn = angle if cfg.align == "exact" else round(angle / ANGLE_STEP) * ANGLE_STEP
    M = cv2.getRotationMatrix2D((float(u), float(v)), math.degrees(turn), 1.0)
    M[:, 2] += (snap(u) - u, snap(v) - v)
    h, w = heights.shape
    return cv2.warpAffine(heights, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def labeled_sample(index: ShardIndex, unit, data: dict, pos: int, item: int, var: int,
                   label_config: LabelConfig) -> tuple[LabeledSample, tuple, np.ndarray | None]:
    """Item ``item`` (at ``pos`` of its block's ``data``; ``var``: its variant, −1 none) as a label map, its
    provenance tuple (:data:`mgmodel.loader.batches.META_FIELDS`) and, where ``data`` holds depth, its
    aligned heights (m)."""
    k, a, _ = unit
    raw = data["depth"][pos] if "depth" in data else None
    if index.kind == "episodes":
        g = int(index.starts[k]) + a + pos
        s = index.view.table.sample(g, data["rgb"][pos], data["mask"][pos])
        flip, degrees = index.variants[var] if var >= 0 else (False, 0)
        if var >= 0:
            s = augment(s, flip, degrees)
            raw = None if raw is None else augment_depth(raw, flip, degrees)
    else:
        g = item
        s = TrainingSample(data["rgb"][pos], data["mask"][pos], float(data["u"][pos]), float(data["v"][pos]),
                           float(data["angle"][pos]), int(data["label"][pos]))
        flip, degrees = bool(index.flip[g]), float(index.degrees[g])
    lab = label_map(s.rgb, s.mask, s.u, s.v, s.angle, s.label, label_config)
    heights = None if raw is None else align(height_image(raw), s.u, s.v, s.angle, label_config)
    return lab, (item, int(index.episode_id[g]), flip, float(degrees), s.angle, s.label), heights
