"""Pictures of the 22 variants, for a person to check flips, rotations and labels (docs/DESIGN.md §4)."""

from __future__ import annotations

import math
import os

import cv2
import numpy as np

from mgdata.augment.transform import VARIANTS, augment
from mgdata.errors import DataError
from mgdata.files.atomic import write_png
from mgdata.episode.labels import BACKGROUND, GRASPABLE, UNGRASPABLE, LabelConfig, LabeledSample, label_map
from mgdata.episode.records import TrainingSample

__all__ = ["overlay", "variants_sheet"]

_COLOURS = {GRASPABLE: (0, 255, 0), UNGRASPABLE: (255, 0, 0)}
_BG_TINT = np.array((40, 90, 255), np.float32)
_ZOOM, _ZOOM_HALF = 4, 10


def overlay(labeled: LabeledSample, tint: float = 0.35) -> np.ndarray:
    """RGB picture of a label map: segment green/red, background tinted blue, unlabeled untouched."""
    img = labeled.image.copy()
    bg = labeled.cls == BACKGROUND
    img[bg] = ((1 - tint) * img[bg] + tint * _BG_TINT).astype(np.uint8)
    for code, colour in _COLOURS.items():
        img[labeled.cls == code] = colour
    return img


def _tile(sample: TrainingSample, flip: bool, degrees: int, cfg: LabelConfig, caption_h: int) -> np.ndarray:
    h, w = sample.mask.shape
    tile = np.full((h + caption_h, w, 3), 255, np.uint8)
    try:
        lab = label_map(*_fields(augment(sample, flip, degrees)), cfg)
    except DataError as e:
        tile[:h] = 160
        cv2.putText(tile, "skipped", (4, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        text = str(e)[:40]
    else:
        img = overlay(lab)
        tile[:h] = img
        cu, cv = lab.centre
        pad = np.pad(img, ((_ZOOM_HALF, _ZOOM_HALF), (_ZOOM_HALF, _ZOOM_HALF), (0, 0)), constant_values=255)
        crop = pad[cv:cv + 2 * _ZOOM_HALF + 1, cu:cu + 2 * _ZOOM_HALF + 1]
        zoom = cv2.resize(crop, None, fx=_ZOOM, fy=_ZOOM, interpolation=cv2.INTER_NEAREST)
        zh, zw = zoom.shape[:2]
        tile[h + 2:h + 2 + zh, w - zw - 2:w - 2] = zoom
        text = f"residual {math.degrees(lab.residual):+.1f} deg" + (f" clipped {lab.clipped}" if lab.clipped else "")
    caption = f"k={VARIANTS.index((flip, degrees))} flip={'Y' if flip else 'N'} {degrees:+d} deg"
    cv2.putText(tile, caption, (4, h + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(tile, text, (4, h + 40), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    return tile


def _fields(s: TrainingSample) -> tuple:
    return s.rgb, s.mask, s.u, s.v, s.angle, s.label


def variants_sheet(sample: TrainingSample, cfg: LabelConfig, path: str | os.PathLike) -> np.ndarray:
    """Write (and return, RGB) a 2×11 PNG of the sample's 22 label maps, each with a 4× zoom of its
    segment, so a person can check flips, rotations and labels at a glance."""
    caption_h = 2 * _ZOOM_HALF * _ZOOM + _ZOOM + 4
    tiles = [_tile(sample, flip, d, cfg, caption_h) for flip, d in VARIANTS]
    gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
    rows = [np.hstack([x for t in tiles[r * 11:(r + 1) * 11] for x in (t, gap)][:-1]) for r in range(2)]
    sheet = np.vstack([rows[0], np.full((8, rows[0].shape[1], 3), 255, np.uint8), rows[1]])
    write_png(path, sheet)
    return sheet
