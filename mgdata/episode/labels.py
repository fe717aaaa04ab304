"""The per-pixel training label map of one grasp sample (docs/DESIGN.md §3, paper eq. 3–8).

Conventions, used by :mod:`mgdata.augment` and the network alike:

- **Angle.** Image coordinates, x to the right, y down. The closing direction of angle θ is the
  vector (cos θ, sin θ), so a growing θ turns *clockwise* on screen. ``cv2.getRotationMatrix2D``
  with +φ degrees turns the picture *counter-clockwise* on screen, which maps a direction θ to
  θ − φ; rotating by φ = θ therefore makes the closing direction point along +x.
- **Rotation.** The sample is rotated about the grasp centre, then shifted by under half a pixel
  so the centre lands on a whole pixel (``floor(x + 0.5)``); the grasp pixel thus never leaves
  the image and the segment is one exact image column.
- **Classes** (``cls``, uint8): the index of the network's output channel, so
  0 = graspable, 1 = ungraspable, 2 = background, and 255 = unlabeled (weight 0; the
  ``ignore_index`` of a cross-entropy). Note the sample label is the other way round: l = 1
  (success) marks the segment with class 0. Cast to int64 for ``torch.nn.functional.cross_entropy``.
- **Segment.** ``segment`` pixels centred on the grasp, orthogonal to the closing direction
  (vertical after the rotation): the official release's 7 finger lines. It is marked whether or
  not the pixels lie on the object mask, and it overrides background.
- **Background** = outside the (3×3 median-smoothed, as in the official release) object mask;
  the area rotated in from outside the image is table: rgb :data:`TABLE_GREY`, class background.
- **Border.** A segment that would leave the image is clipped and counted in
  :attr:`LabeledSample.clipped` (``on_border="clip"``), or refused with :class:`DataError`
  (``on_border="raise"``); never silently shortened.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from mgdata.errors import DataError
from mgdata.episode.records import ANGLE_STEP

__all__ = ["BACKGROUND", "GRASPABLE", "TABLE_GREY", "TAU", "UNGRASPABLE", "UNLABELED", "LabelConfig", "LabeledSample",
           "label_map", "snap", "wrap"]

GRASPABLE, UNGRASPABLE, BACKGROUND, UNLABELED = 0, 1, 2, 255
#: The grey of the synthetic and simulated table (RGB); fills area rotated in from outside.
TABLE_GREY = (128, 128, 128)
TAU = 2 * math.pi
_MASK_TO_CLASS = np.full(256, UNLABELED, np.uint8)
_MASK_TO_CLASS[0] = BACKGROUND


@dataclass(frozen=True)
class LabelConfig:
    """``align="exact"`` rotates by the sample's own angle; ``"bin"`` by the nearest of the 16
    inference angles k·π/8, which keeps an augmentation's ±5° as a residual tilt of the object
    against the horizontal segment (the official release's jitter)."""

    segment: int = 7
    w_pos: float = 120.0
    w_neg: float = 120.0
    w_bg: float = 0.1
    median: int = 3
    on_border: str = "clip"
    align: str = "bin"

    def __post_init__(self):
        if self.segment < 1 or self.segment % 2 == 0:
            raise DataError(f"LabelConfig.segment: {self.segment} must be a positive odd number (centred on the grasp)")
        for name in ("w_pos", "w_neg", "w_bg"):
            w = getattr(self, name)
            if not (math.isfinite(w) and w >= 0):
                raise DataError(f"LabelConfig.{name}: {w} must be a finite non-negative weight")
        if self.median not in (0, 1) and (self.median < 0 or self.median % 2 == 0):
            raise DataError(f"LabelConfig.median: {self.median} must be 0/1 (off) or an odd kernel size")
        if self.on_border not in ("clip", "raise"):
            raise DataError(f"LabelConfig.on_border: {self.on_border!r} is not 'clip' or 'raise'")
        if self.align not in ("exact", "bin"):
            raise DataError(f"LabelConfig.align: {self.align!r} is not 'exact' or 'bin'")

    def weight_table(self) -> np.ndarray:
        """Class code → loss weight, as a 256-entry lookup (unlabeled and unused codes → 0)."""
        table = np.zeros(256, np.float32)
        table[[GRASPABLE, UNGRASPABLE, BACKGROUND]] = self.w_pos, self.w_neg, self.w_bg
        return table


@dataclass
class LabeledSample:
    image: np.ndarray  # H×W×3 uint8, closing direction rotated to horizontal
    cls: np.ndarray  # H×W uint8 class codes (module docstring)
    weight: np.ndarray  # H×W float32 loss weights, weight_table()[cls]
    centre: tuple[int, int]  # (u', v') grasp pixel in the rotated image
    clipped: int  # segment pixels that fell outside the image
    residual: float  # closing direction in the rotated image, radians in [−π, π]; 0 when align="exact"


def snap(x: float) -> int:
    """Nearest whole pixel, halves rounded up (Python's round() rounds halves to even)."""
    return math.floor(x + 0.5)


def wrap(angle: float) -> float:
    """``angle`` mod 2π, guaranteed in [0, 2π) (a tiny negative would otherwise give 2π)."""
    a = angle % TAU
    return 0.0 if a >= TAU else a


def _check(rgb: np.ndarray, mask: np.ndarray, u: float, v: float, angle: float, label: int) -> None:
    if not (isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3):
        raise DataError(f"rgb: expected an H×W×3 uint8 array, got {getattr(rgb, 'dtype', type(rgb))} "
                        f"{getattr(rgb, 'shape', '')}")
    if not (isinstance(mask, np.ndarray) and mask.shape == rgb.shape[:2] and mask.dtype in (np.bool_, np.uint8)):
        raise DataError(f"mask: expected a bool/uint8 {rgb.shape[:2]} array, got {getattr(mask, 'dtype', type(mask))} "
                        f"{getattr(mask, 'shape', '')}")
    h, w = mask.shape
    if not (math.isfinite(u) and math.isfinite(v) and 0 <= snap(u) < w and 0 <= snap(v) < h):
        raise DataError(f"grasp centre ({u}, {v}) is outside the {w}x{h} image")
    if not math.isfinite(angle):
        raise DataError(f"grasp angle {angle} is not finite")
    if label not in (0, 1):
        raise DataError(f"label {label!r} must be 0 (failure) or 1 (success)")


def label_map(rgb: np.ndarray, mask: np.ndarray, u: float, v: float, angle: float, label: int,
              cfg: LabelConfig = LabelConfig()) -> LabeledSample:
    """Rotate one sample so its closing direction is horizontal and build class and weight maps."""
    _check(rgb, mask, u, v, angle, label)
    h, w = mask.shape
    turn = angle if cfg.align == "exact" else round(angle / ANGLE_STEP) * ANGLE_STEP
    cu, cv = snap(u), snap(v)
    M = cv2.getRotationMatrix2D((float(u), float(v)), math.degrees(turn), 1.0)
    M[:, 2] += (cu - u, cv - v)
    m = np.ascontiguousarray(mask if mask.dtype == np.bool_ else mask != 0).view(np.uint8)
    if cfg.median > 1:
        m = cv2.medianBlur(m, cfg.median)
    image = cv2.warpAffine(np.ascontiguousarray(rgb), M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                           borderValue=TABLE_GREY)
    m = cv2.warpAffine(m, M, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cls = cv2.LUT(m, _MASK_TO_CLASS)
    half = cfg.segment // 2
    top, bottom = max(cv - half, 0), min(cv + half, h - 1)
    clipped = cfg.segment - (bottom - top + 1)
    if clipped and cfg.on_border == "raise":
        raise DataError(f"grasp ({u}, {v}): {clipped} of the {cfg.segment} segment pixels would leave the "
                        f"{w}x{h} image; use LabelConfig(on_border='clip') to keep it clipped")
    cls[top:bottom + 1, cu] = GRASPABLE if label == 1 else UNGRASPABLE
    residual = math.remainder(angle - turn, TAU)
    return LabeledSample(image, cls, cv2.LUT(cls, cfg.weight_table()), (cu, cv), clipped, residual)
