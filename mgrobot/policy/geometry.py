"""The mask geometry the policies share: an object's outline cropped for fast antipodal checks,
whether a grasp's contacts lie within the fingers' reach, and whether an open finger comes down on
something (the antipodal baseline scores with it, a network's ``clear`` rule filters with it)."""

from __future__ import annotations

import math

import numpy as np

from mgrobot.sim.antipodal import antipodal_check, fingertip_stop

__all__ = ["MaskView", "fingers_hit", "object_views", "within_reach"]


def object_views(mask: np.ndarray, heights: np.ndarray) -> tuple[MaskView, MaskView | None]:
    """An object's whole outline, and the outline of the part of it that stands above where the
    fingertips stop under its top (None where that is all of it)."""
    top = float(heights[mask].max())
    above = mask & (heights >= fingertip_stop(top))
    whole = MaskView(mask)
    return whole, (MaskView(mask, above) if above.any() and above.sum() < mask.sum() else None)


class MaskView:
    """One object's mask cropped to its bounding box, for fast antipodal checks in image coordinates.

    The crop is exact: outside it the object's mask is empty, which is what the checks assume
    beyond the array anyway. It halves the cost of a check on a 224² image. With ``part`` the
    checks see only that part of the object (its pixels above the fingertips' stop); the crop,
    centroid and size stay the whole object's.
    """

    def __init__(self, mask: np.ndarray, part: np.ndarray | None = None):
        vs, us = np.nonzero(mask)
        self.u0, self.v0 = max(int(us.min()) - 2, 0), max(int(vs.min()) - 2, 0)
        box = np.s_[self.v0:int(vs.max()) + 3, self.u0:int(us.max()) + 3]
        self.solid = mask[box]
        self.mask = self.solid if part is None else part[box]
        self.centroid = (float(us.mean()), float(vs.mean()))
        self.size = math.sqrt(len(us))

    def covers(self, u: int, v: int) -> bool:
        """Whether pixel (u, v) lies on the part this view checks."""
        return bool(self.mask[v - self.v0, u - self.u0])

    def check(self, u: float, v: float, angle: float, opening_px: float,
              tol_deg: float) -> tuple[float, int, int, float, tuple] | None:
        """(quality = cos of the worse contact angle, contact midpoint u, v, width px, the two contacts
        (u, v)), or None when the line misses the object, the object is wider than the opening, or a
        normal is undefined."""
        found = antipodal_check(self.mask, u - self.u0, v - self.v0, angle, opening_px, tol_deg)
        if not math.isfinite(found.theta1):
            return None
        cu = int(round((found.c1[0] + found.c2[0]) / 2))
        cv = int(round((found.c1[1] + found.c2[1]) / 2))
        if not self.solid[cv, cu]:  # a concave chord: keep the sampled pixel
            cu, cv = int(round(u - self.u0)), int(round(v - self.v0))
        quality = math.cos(max(found.theta1, found.theta2))
        contacts = tuple((c[0] + self.u0, c[1] + self.v0) for c in (found.c1, found.c2))
        return quality, cu + self.u0, cv + self.v0, found.width_px, contacts

    def off_centre(self, u: float, v: float) -> float:
        """Distance from the mask centroid in units of the object's size (√area)."""
        return math.hypot(u - self.centroid[0], v - self.centroid[1]) / self.size


def within_reach(heights: np.ndarray, union: np.ndarray, u: int, v: int, contacts, tip: float) -> bool:
    """Whether both contacts see a surface at or above ``tip``, the height where the gripper will stop
    its fingertips for this grasp: each is looked at 1–3 px inside the mask along the closing line."""
    h, w = union.shape
    for cu, cv in contacts:
        norm = math.hypot(u - cu, v - cv) or 1.0
        seen = []
        for k in (1, 2, 3):  # px inward, toward the grasp centre
            x, y = int(round(cu + (u - cu) / norm * k)), int(round(cv + (v - cv) / norm * k))
            if 0 <= x < w and 0 <= y < h and union[y, x]:
                seen.append(heights[y, x])
        if seen and max(seen) < tip:
            return False
    return True


def fingers_hit(union: np.ndarray, u, v, angle, opening_px, thickness_px, pad_px,
                outside: bool = False) -> np.ndarray:
    """For each grasp (arrays broadcast to N), whether an open finger would come down on ``union``.

    Each finger's footprint (``thickness_px`` along the closing line, ``pad_px`` across it, centred
    ``(opening_px + thickness_px) / 2`` from the grasp centre) is sampled at 3 × 5 points; points
    off the image count as ``outside`` (False: clear; True: occupied, as the camera did not see them).
    """
    u, v, angle, opening_px, thickness_px, pad_px = (
        a.reshape(-1, 1, 1, 1) for a in np.broadcast_arrays(*(np.asarray(x, np.float64) for x in
                                                              (u, v, angle, opening_px, thickness_px, pad_px))))
    gx, gy = np.cos(angle), np.sin(angle)
    nx, ny = -gy, gx
    side = np.array([-1.0, 1.0]).reshape(1, 2, 1, 1)
    a = np.linspace(-0.5, 0.5, 3).reshape(1, 1, 3, 1) * thickness_px  # along the closing line
    b = np.linspace(-0.5, 0.5, 5).reshape(1, 1, 1, 5) * pad_px  # across it
    reach = side * (opening_px + thickness_px) / 2
    x = np.round(u + reach * gx + a * gx + b * nx).astype(np.int64)
    y = np.round(v + reach * gy + a * gy + b * ny).astype(np.int64)
    h, w = union.shape
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    hit = np.full(x.shape, outside, bool)
    hit[inside] = union[y[inside], x[inside]]
    return hit.reshape(len(hit), -1).any(axis=1)
