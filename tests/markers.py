"""A sub-pixel grasp marker drawn into an image, and its measurement after a transform.

Channel 0 carries a Gaussian line through the grasp along the closing direction (centre and
axis), channel 1 a blob further along +direction (which end is which); both sit on table grey,
so the area a rotation fills in with grey adds nothing to the measurement.
"""

from __future__ import annotations

import math

import numpy as np

from mgdata.episode.records import TrainingSample

GREY, HALF, BLOB, SIGMA = 128, 16.0, 11.0, 1.3


def marker_sample(h: int, w: int, u: float, v: float, angle: float, label: int = 1) -> TrainingSample:
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    dx, dy = math.cos(angle), math.sin(angle)
    t = np.clip((x - u) * dx + (y - v) * dy, -HALF, HALF)
    d2 = (x - u - t * dx) ** 2 + (y - v - t * dy) ** 2
    blob = (x - u - BLOB * dx) ** 2 + (y - v - BLOB * dy) ** 2
    rgb = np.full((h, w, 3), GREY, np.float64)
    rgb[..., 0] += 120 * np.exp(-d2 / (2 * SIGMA**2))
    rgb[..., 1] += 120 * np.exp(-blob / (2 * SIGMA**2))
    mask = d2 < 9
    return TrainingSample(np.round(rgb).astype(np.uint8), mask, u, v, angle, label)


def measure(rgb: np.ndarray) -> tuple[float, float, float]:
    """(u, v, angle in [0, 2π)) of the marker, from intensity moments only."""
    y, x = np.mgrid[0:rgb.shape[0], 0:rgb.shape[1]].astype(np.float64)
    e = np.clip(rgb[..., 0].astype(np.float64) - GREY, 0, None)
    b = np.clip(rgb[..., 1].astype(np.float64) - GREY, 0, None)
    u, v = (e * x).sum() / e.sum(), (e * y).sum() / e.sum()
    mxx, myy, mxy = ((e * (x - u) ** 2).sum(), (e * (y - v) ** 2).sum(), (e * (x - u) * (y - v)).sum())
    axis = 0.5 * math.atan2(2 * mxy, mxx - myy)
    bu, bv = (b * x).sum() / b.sum() - u, (b * y).sum() / b.sum() - v
    if bu * math.cos(axis) + bv * math.sin(axis) < 0:
        axis += math.pi
    return u, v, axis % (2 * math.pi)


def angle_error(a: float, b: float) -> float:
    """Smallest absolute difference of two angles, in degrees."""
    return abs(math.degrees(math.remainder(a - b, 2 * math.pi)))
