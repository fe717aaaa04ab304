"""The image-space antipodal rule (paper eq. 5–7) on synthetic masks; no simulator."""

import math

import cv2
import numpy as np
import pytest

from mgrobot.sim.antipodal import antipodal_check, chord, closing_contacts, inward_normal


def rect(cx=112, cy=112, w=30, h=60, angle_deg=0.0, size=224):
    mask = np.zeros((size, size), np.uint8)
    box = cv2.boxPoints(((cx, cy), (w, h), angle_deg))
    cv2.fillConvexPoly(mask, np.round(box).astype(np.int32), 1)
    return mask.astype(bool)


def disc(r=20, size=224):
    mask = np.zeros((size, size), np.uint8)
    cv2.circle(mask, (size // 2, size // 2), r, 1, -1)
    return mask.astype(bool)


def test_rectangle_across_its_width_is_antipodal():
    c = antipodal_check(rect(), 112, 112, 0.0, max_width_px=44)
    assert c.antipodal and c.reason == "ok"
    assert c.theta1 < 1e-6 and c.theta2 < 1e-6
    assert c.width_px == pytest.approx(30, abs=1.5)
    assert c.c1[0] > c.c2[0]  # c1 lies on the +g side
    assert np.allclose(c.n1, (-1, 0), atol=1e-6) and np.allclose(c.n2, (1, 0), atol=1e-6)


def test_slanted_grasp_is_not_antipodal():
    c = antipodal_check(rect(), 112, 112, math.radians(30), max_width_px=44)
    assert not c.antipodal and c.reason == "not_antipodal"
    assert c.theta1 == pytest.approx(math.radians(30), abs=math.radians(3))
    assert c.theta2 == pytest.approx(math.radians(30), abs=math.radians(3))


def test_rotated_rectangle_grasped_along_its_short_axis():
    mask = rect(w=26, h=70, angle_deg=35)
    # cv2 turns the box's width axis to image angle 35°: closing along it is antipodal, across it is too wide
    assert antipodal_check(mask, 112, 112, math.radians(35), max_width_px=44).antipodal
    assert antipodal_check(mask, 112, 112, math.radians(35 + 90), max_width_px=44).reason == "too_wide"


def test_tolerance_decides_borderline_grasps():
    mask = rect()
    assert not antipodal_check(mask, 112, 112, math.radians(10), 44, tol_deg=5).antipodal
    assert antipodal_check(mask, 112, 112, math.radians(10), 44, tol_deg=15).antipodal


@pytest.mark.parametrize("angle", np.linspace(0, 2 * math.pi, 9)[:-1])
def test_disc_through_centre_is_antipodal_every_way(angle):
    c = antipodal_check(disc(), 112, 112, float(angle), max_width_px=60)
    assert c.antipodal and max(c.theta1, c.theta2) < math.radians(5)


def test_disc_off_centre_chord_is_not_antipodal():
    c = antipodal_check(disc(), 112, 125, 0.0, max_width_px=60)
    assert not c.antipodal and c.theta1 > math.radians(30)


def test_empty_and_too_wide():
    mask = rect()
    assert closing_contacts(mask, 20, 20, 0.0, 44) == "empty"
    assert antipodal_check(mask, 112, 112, math.pi / 2, max_width_px=44).reason == "too_wide"
    assert antipodal_check(mask, 112, 112, math.pi / 2, max_width_px=80).antipodal


def test_grasp_centre_off_the_mask_still_finds_both_sides():
    mask = rect()  # u 97..127
    c1, c2 = closing_contacts(mask, 90, 112, 0.0, max_width_px=80)
    assert c1[0] == pytest.approx(127.5, abs=1) and c2[0] == pytest.approx(96.5, abs=1)


def test_non_convex_contacts_are_where_fingers_first_meet_the_object():
    mask = rect(w=60, h=20) | rect(cx=112, cy=130, w=20, h=40)  # a T: bar on top, stem below
    c1, c2 = closing_contacts(mask, 112, 140, 0.0, max_width_px=44)  # across the stem only
    assert c1[0] - c2[0] == pytest.approx(20, abs=1.5)


def test_chord_and_normals():
    mask = rect()
    assert chord(mask, 112, 112, 0.0) == pytest.approx(30, abs=1)
    assert chord(mask, 112, 112, math.pi / 2) == pytest.approx(60, abs=1)
    assert chord(mask, 10, 10, 0.0) is None
    n = inward_normal(mask, (127.5, 112.0))
    assert np.allclose(n, (-1, 0), atol=1e-3)
    assert inward_normal(np.ones((50, 50), bool), (25.0, 25.0)) is None  # no contour nearby
