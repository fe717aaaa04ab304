"""The image-space antipodal rule (paper eq. 5–7), computed from an object mask.

A grasp is a pixel p = (u, v) and an image angle φ; the fingers close along g = (cos φ, sin φ)
in (u, v) coordinates (v points down). The two contacts c1, c2 are where the fingers, coming in
from either end of the opening, first meet the mask; n1, n2 are the mask's *inward* contour
normals there (the gradient of the smoothed mask). With g = (c1 − c2)/‖c1 − c2‖ the grasp is
antipodal when

    θ1 = arccos(−n1·g) < tol,   θ2 = arccos(n2·g) < tol,

which also gives the paper's third condition arccos(n1·n2) > π − 2·tol.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from mgrobot.sim.constants import (DEPTH_FRACTION, FINGER_THICKNESS, GRASP_DEPTH, MAX_OPENING, MIN_TIP_HEIGHT,
                                   PAD_WIDTH)

_STEP = 0.5  # px between samples along the closing line


@dataclass(frozen=True)
class AntipodalCheck:
    antipodal: bool
    reason: str  # ok | not_antipodal | empty | too_wide | no_normal
    c1: tuple[float, float] | None = None  # contact on the +g side (u, v)
    c2: tuple[float, float] | None = None
    n1: tuple[float, float] | None = None  # inward unit normals
    n2: tuple[float, float] | None = None
    theta1: float = math.nan  # radians
    theta2: float = math.nan
    width_px: float = math.nan  # |c1 − c2|


def _line(mask: np.ndarray, u: float, v: float, angle: float, half: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mask samples along the closing line from p + half·g down to p − half·g."""
    t = np.arange(half, -half - 1e-9, -_STEP)
    g = np.array([math.cos(angle), math.sin(angle)])
    pts = np.array([u, v]) + t[:, None] * g
    iu, iv = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
    h, w = mask.shape
    ok = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    inside = np.zeros(len(t), bool)
    inside[ok] = mask[iv[ok], iu[ok]]
    return t, pts, inside


def chord(mask: np.ndarray, u: int, v: int, angle: float) -> float | None:
    """Length (px) of the run of mask pixels through (u, v) along the closing direction; None off the mask."""
    h, w = mask.shape
    if not (0 <= v < h and 0 <= u < w and mask[v, u]):
        return None
    t, _, inside = _line(mask, u, v, angle, math.hypot(h, w))
    centre = int(np.argmin(np.abs(t)))
    out_hi = np.nonzero(~inside[:centre])[0]
    out_lo = np.nonzero(~inside[centre:])[0]
    hi = t[out_hi[-1]] if out_hi.size else t[0]
    lo = t[centre + out_lo[0]] if out_lo.size else t[-1]
    return float(hi - lo - _STEP)


def closing_contacts(mask: np.ndarray, u: float, v: float, angle: float,
                     max_width_px: float | None = None) -> tuple[tuple[float, float], tuple[float, float]] | str:
    """Contacts (c1, c2) of fingers closing from p ± max_width_px/2 along g; or 'empty' / 'too_wide'."""
    half = max_width_px / 2 if max_width_px else math.hypot(*mask.shape)
    t, pts, inside = _line(mask, u, v, angle, half)
    hits = np.nonzero(inside)[0]
    if hits.size == 0:
        return "empty"
    if inside[0] or inside[-1]:
        return "too_wide"
    i1, i2 = hits[0], hits[-1]
    c1 = (pts[i1] + pts[i1 - 1]) / 2  # halfway between the last outside and the first inside sample
    c2 = (pts[i2] + pts[i2 + 1]) / 2
    return (float(c1[0]), float(c1[1])), (float(c2[0]), float(c2[1]))


def inward_normal(mask: np.ndarray, point: tuple[float, float], sigma: float = 2.0) -> np.ndarray | None:
    """Unit normal of the mask contour at ``point`` pointing into the object (None where flat)."""
    r = int(math.ceil(3 * sigma)) + 2
    cu, cv = int(round(point[0])), int(round(point[1]))
    padded = np.pad(mask.astype(np.float32), r + 1)
    patch = padded[cv + 1: cv + 2 * r + 2, cu + 1: cu + 2 * r + 2]
    smooth = cv2.GaussianBlur(patch, (0, 0), sigma)
    gy, gx = np.gradient(smooth)
    fu, fv = point[0] - cu + r, point[1] - cv + r
    g = np.array([_bilinear(gx, fu, fv), _bilinear(gy, fu, fv)])
    norm = float(np.linalg.norm(g))
    return g / norm if norm > 1e-3 else None


def _bilinear(img: np.ndarray, x: float, y: float) -> float:
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    ax, ay = x - x0, y - y0
    p = img[y0:y0 + 2, x0:x0 + 2]
    return float((1 - ay) * ((1 - ax) * p[0, 0] + ax * p[0, 1]) + ay * ((1 - ax) * p[1, 0] + ax * p[1, 1]))


def antipodal_check(mask: np.ndarray, u: float, v: float, angle: float, max_width_px: float | None = None,
                    tol_deg: float = 15.0, sigma: float = 2.0) -> AntipodalCheck:
    """Apply the image-space antipodal rule to the grasp (u, v, angle) on ``mask``."""
    contacts = closing_contacts(mask, u, v, angle, max_width_px)
    if isinstance(contacts, str):
        return AntipodalCheck(False, contacts)
    c1, c2 = contacts
    diff = np.subtract(c1, c2)
    width = float(np.linalg.norm(diff))
    g = diff / width if width > 1e-9 else np.array([math.cos(angle), math.sin(angle)])
    n1, n2 = inward_normal(mask, c1, sigma), inward_normal(mask, c2, sigma)
    if n1 is None or n2 is None:
        return AntipodalCheck(False, "no_normal", c1, c2, width_px=width)
    theta1 = math.acos(float(np.clip(-n1 @ g, -1, 1)))
    theta2 = math.acos(float(np.clip(n2 @ g, -1, 1)))
    tol = math.radians(tol_deg)
    ok = theta1 < tol and theta2 < tol
    return AntipodalCheck(ok, "ok" if ok else "not_antipodal", c1, c2, tuple(n1.tolist()), tuple(n2.tolist()),
                          theta1, theta2, width)


def fingertip_height(heights: np.ndarray, mask: np.ndarray, u: float, v: float, angle: float, mpp: float, *,
                     opening: float = MAX_OPENING, finger_thickness: float = FINGER_THICKNESS,
                     pad_width: float = PAD_WIDTH, grasp_depth: float = GRASP_DEPTH,
                     depth_fraction: float = DEPTH_FRACTION, min_tip_height: float = MIN_TIP_HEIGHT
                     ) -> tuple[float, float]:
    """(fingertip height, top) in m of a grasp at pixel (u, v): ``top`` is the highest object point
    ``heights`` shows under the strip the open fingers sweep while closing, and the fingertips stop
    ``grasp_depth`` below it (at most ``depth_fraction`` of it). The gripper comes down by this rule,
    and a planner checks with it that the surfaces it means to close on lie within the fingers' reach.
    """
    length = (opening + 2 * finger_thickness) / mpp
    box = cv2.boxPoints(((float(u), float(v)), (length, pad_width / mpp), math.degrees(angle)))
    strip = np.zeros(heights.shape, np.uint8)
    cv2.fillConvexPoly(strip, np.round(box).astype(np.int32), 1)
    under = heights[(strip > 0) & mask]
    top = float(under.max()) if under.size else 0.0
    return fingertip_stop(top, grasp_depth=grasp_depth, depth_fraction=depth_fraction,
                          min_tip_height=min_tip_height), top


def fingertip_stop(top: float, *, grasp_depth: float = GRASP_DEPTH, depth_fraction: float = DEPTH_FRACTION,
                   min_tip_height: float = MIN_TIP_HEIGHT) -> float:
    """Height (m) where the fingertips stop under a highest point ``top``: the rule of :func:`fingertip_height`."""
    return max(top - min(grasp_depth, depth_fraction * top), min_tip_height)
