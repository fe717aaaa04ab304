"""The paper's 22 augmented variants of a training sample (DESIGN §4: 6,370 × 22 = 140,140).

A variant is a vertical flip (or none) followed by a rotation of ``degrees`` about the image
centre ((W−1)/2, (H−1)/2), in that order (``schemas/augmented_sample/1.json``). Image, mask, grasp
centre and angle all go through the same 2×3 affine matrix, so they stay consistent:

- flip: v → H−1−v, θ → −θ (mod 2π);
- rotation: +degrees turns the picture counter-clockwise on screen (``cv2.getRotationMatrix2D``),
  which maps θ → θ − degrees (angle conventions: :mod:`mgdata.labels`).

The augmented centre is kept as a float and the angle continuous (±5° is off the 16-bin grid);
:func:`mgdata.labels.label_map` takes both as they are.
"""

from __future__ import annotations

import math
import os

import cv2
import numpy as np

from mgdata.errors import DataError
from mgdata.labels import BACKGROUND, GRASPABLE, TABLE_GREY, UNGRASPABLE, LabelConfig, LabeledSample, label_map, wrap
from mgdata.records import TrainingSample
from mgdata.schema import CURRENT, validate

AUGMENTED_SCHEMA = "metagrasp.augmented_sample"
DEGREES = tuple(range(-5, 6))
#: Variant k ↔ (flip, degrees): k = 11·flip + (degrees + 5), i.e. the unflipped −5…+5 then the flipped.
VARIANTS: tuple[tuple[bool, int], ...] = tuple((flip, d) for flip in (False, True) for d in DEGREES)


def item(j: int) -> tuple[int, bool, int]:
    """Item j of an augmented dataset → (source sample index, flip, degrees)."""
    if j < 0:
        raise DataError(f"augmented item {j}: indices start at 0")
    i, k = divmod(j, len(VARIANTS))
    return (i, *VARIANTS[k])


def matrix(height: int, width: int, flip: bool, degrees: float) -> np.ndarray:
    """The 2×3 affine of variant (flip, degrees) on a height×width image."""
    M = cv2.getRotationMatrix2D(((width - 1) / 2, (height - 1) / 2), float(degrees), 1.0)
    if flip:
        M = M @ np.array([[1.0, 0, 0], [0, -1, height - 1], [0, 0, 1]])
    return M


def augment(sample: TrainingSample, flip: bool, degrees: float) -> TrainingSample:
    """The sample under one variant; refuses a grasp centre the rotation moves out of the image."""
    h, w = sample.mask.shape
    if sample.rgb.shape != (h, w, 3) or sample.rgb.dtype != np.uint8:
        raise DataError(f"augment: rgb {sample.rgb.dtype} {sample.rgb.shape} does not match the {w}x{h} mask")
    if not (math.isfinite(degrees) and -180 <= degrees <= 180):
        raise DataError(f"augment: degrees {degrees} is outside [-180, 180]")
    M = matrix(h, w, flip, degrees)
    u, v = M @ (float(sample.u), float(sample.v), 1.0)
    if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
        raise DataError(f"augment: grasp ({sample.u}, {sample.v}) leaves the {w}x{h} image under flip={flip}, "
                        f"degrees={degrees} (lands at ({u:.1f}, {v:.1f})); skip this variant")
    mask = np.ascontiguousarray(sample.mask, dtype=np.bool_).view(np.uint8)
    if degrees == 0:
        rgb = np.ascontiguousarray(sample.rgb[::-1] if flip else sample.rgb.copy())
        mask = np.ascontiguousarray(mask[::-1] if flip else mask.copy())
    else:
        rgb = cv2.warpAffine(np.ascontiguousarray(sample.rgb), M, (w, h), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=TABLE_GREY)
        mask = cv2.warpAffine(mask, M, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    angle = wrap((-sample.angle if flip else sample.angle) - math.radians(degrees))
    return TrainingSample(rgb, mask.view(np.bool_), float(u), float(v), angle, sample.label)


def provenance(source_episode_id: int, source_shard: str, flip: bool, degrees: float) -> dict:
    """The schema-valid provenance record of one augmented sample."""
    doc = {
        "schema": AUGMENTED_SCHEMA,
        "schema_version": CURRENT[AUGMENTED_SCHEMA],
        "source_episode_id": int(source_episode_id),
        "source_shard": str(source_shard),
        "flip": bool(flip),
        "degrees": float(degrees),
    }
    validate(AUGMENTED_SCHEMA, doc, "augmented sample")
    return doc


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
    if not cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise DataError(f"variants_sheet: could not write {path}")
    return sheet
