"""The geometry of the paper's 22 augmented variants of a training sample (docs/DESIGN.md §4).

A variant is a vertical flip (or none) followed by a rotation of ``degrees`` about the image
centre ((W−1)/2, (H−1)/2), in that order (``schemas/augmented_sample/1.json``). Image, mask, grasp
centre and angle all go through the same 2×3 affine matrix, so they stay consistent:

- flip: v → H−1−v, θ → −θ (mod 2π);
- rotation: +degrees turns the picture counter-clockwise on screen (``cv2.getRotationMatrix2D``),
  which maps θ → θ − degrees (angle conventions: :mod:`mgdata.episode.labels`).

The augmented centre is kept as a float and the angle continuous (±5° is off the 16-bin grid);
:func:`mgdata.episode.labels.label_map` takes both as they are.

Depth (:func:`augment_depth`) goes through the same matrix by nearest neighbour: a pixel without a
reading (0) stays one and never blends into its neighbours, and the area rotated in from outside
the image has no reading either.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from mgdata.errors import DataError
from mgdata.episode.labels import TABLE_GREY, wrap
from mgdata.episode.records import TrainingSample

__all__ = ["DEGREES", "FLIP_VARIANTS", "VARIANTS", "augment", "augment_depth", "item", "matrix"]

DEGREES = tuple(range(-5, 6))
#: Variant k ↔ (flip, degrees): k = 11·flip + (degrees + 5), i.e. the unflipped −5…+5 then the flipped.
VARIANTS: tuple[tuple[bool, int], ...] = tuple((flip, d) for flip in (False, True) for d in DEGREES)
#: The flip-only ablation of the 22x augmentation: the sample as it is and upside down, no rotation.
FLIP_VARIANTS: tuple[tuple[bool, int], ...] = ((False, 0), (True, 0))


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
    M = _variant(h, w, flip, degrees)
    u, v = M @ (float(sample.u), float(sample.v), 1.0)
    if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
        raise DataError(f"augment: grasp ({sample.u}, {sample.v}) leaves the {w}x{h} image under flip={flip}, "
                        f"degrees={degrees} (lands at ({u:.1f}, {v:.1f})); skip this variant")
    if degrees == 0:
        rgb = np.ascontiguousarray(sample.rgb[::-1] if flip else sample.rgb.copy())
    else:
        rgb = cv2.warpAffine(np.ascontiguousarray(sample.rgb), M, (w, h), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=TABLE_GREY)
    mask = _nearest(np.ascontiguousarray(sample.mask, dtype=np.bool_).view(np.uint8), M, flip, degrees)
    angle = wrap((-sample.angle if flip else sample.angle) - math.radians(degrees))
    return TrainingSample(rgb, mask.view(np.bool_), float(u), float(v), angle, sample.label)


def augment_depth(depth: np.ndarray, flip: bool, degrees: float) -> np.ndarray:
    """A sample's depth image (H×W float32 metres, 0 = no reading) under the variant :func:`augment` gives its image."""
    if depth.ndim != 2 or depth.dtype != np.float32:
        raise DataError(f"augment: depth {depth.dtype} {depth.shape} is not an H×W float32 image")
    return _nearest(depth, _variant(*depth.shape, flip, degrees), flip, degrees)


def _variant(height: int, width: int, flip: bool, degrees: float) -> np.ndarray:
    """:func:`matrix`, for a ``degrees`` the variants may take (within ±180°, finite); DataError otherwise."""
    if not (math.isfinite(degrees) and -180 <= degrees <= 180):
        raise DataError(f"augment: degrees {degrees} is outside [-180, 180]")
    return matrix(height, width, flip, degrees)


def _nearest(image: np.ndarray, M: np.ndarray, flip: bool, degrees: float) -> np.ndarray:
    """``image`` under the variant (its matrix ``M``) by nearest neighbour, the area from outside the
    image 0: a mask's pixels and a depth's missing readings (0) stay what they are, never blended."""
    if degrees == 0:
        return np.ascontiguousarray(image[::-1] if flip else image.copy())
    h, w = image.shape[:2]
    return cv2.warpAffine(np.ascontiguousarray(image), M, (w, h), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
