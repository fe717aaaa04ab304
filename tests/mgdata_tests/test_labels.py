import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from markers import angle_error, marker_sample, measure
from mgdata.errors import DataError
from mgdata.episode.labels import (BACKGROUND, GRASPABLE, TABLE_GREY, UNGRASPABLE, UNLABELED, LabelConfig, label_map,
                           snap)
from mgdata.episode.records import ANGLE_STEP
from mgdata.episode.synthetic import synthetic_episode

H = W = 224
FAST = settings(max_examples=40, deadline=None)
WEIGHTS = {GRASPABLE: 120.0, UNGRASPABLE: 120.0, BACKGROUND: np.float32(0.1), UNLABELED: 0.0}


def _blob_mask(seed: int = 0) -> np.ndarray:
    return synthetic_episode(seed).pre_mask


@FAST
@given(u=st.floats(40, W - 41), v=st.floats(40, H - 41), angle=st.floats(0, 2 * math.pi, exclude_max=True),
       align=st.sampled_from(["exact", "bin"]))
def test_closing_direction_becomes_horizontal_at_the_centre(u, v, angle, align):
    s = marker_sample(H, W, u, v, angle)
    lab = label_map(s.rgb, s.mask, s.u, s.v, s.angle, s.label, LabelConfig(align=align))
    mu, mv, ma = measure(lab.image)
    assert lab.centre == (snap(u), snap(v))
    assert math.hypot(mu - lab.centre[0], mv - lab.centre[1]) <= 0.5
    assert angle_error(ma, lab.residual) <= 0.5
    if align == "exact":
        assert lab.residual == pytest.approx(0, abs=1e-12)
    else:
        assert abs(lab.residual) <= ANGLE_STEP / 2 + 1e-12
        assert angle_error(angle - lab.residual, round(angle / ANGLE_STEP) * ANGLE_STEP) < 1e-9


@FAST
@given(u=st.floats(-0.5, W - 0.51), v=st.floats(-0.5, H - 0.51), angle=st.floats(0, 2 * math.pi),
       label=st.sampled_from([0, 1]), seed=st.integers(0, 50), segment=st.sampled_from([1, 3, 7, 9]))
def test_segment_classes_and_weights(u, v, angle, label, seed, segment):
    ep = synthetic_episode(seed)
    lab = label_map(ep.pre_rgb, ep.pre_mask, u, v, angle, label, LabelConfig(segment=segment))
    cu, cv = lab.centre
    half = segment // 2
    assert lab.cls.shape == lab.weight.shape == (H, W) and lab.image.shape == (H, W, 3)
    assert lab.cls.dtype == np.uint8 and lab.weight.dtype == np.float32
    assert set(np.unique(lab.cls)) <= {GRASPABLE, UNGRASPABLE, BACKGROUND, UNLABELED}
    want, other = (GRASPABLE, UNGRASPABLE) if label else (UNGRASPABLE, GRASPABLE)
    assert not (lab.cls == other).any()
    rows, cols = np.nonzero(lab.cls == want)
    assert set(cols) == {cu} and set(rows) == set(range(max(cv - half, 0), min(cv + half, H - 1) + 1))
    assert lab.clipped == max(0, half - cv) + max(0, cv + half - (H - 1))
    assert len(rows) + lab.clipped == segment
    expected = np.vectorize(lambda c: WEIGHTS[int(c)], otypes=[np.float32])(lab.cls)
    np.testing.assert_array_equal(lab.weight, expected)


@pytest.mark.parametrize("quarter", [0, 1, 2, 3])
def test_quarter_turns_match_an_explicit_pixel_mapping(quarter):
    ep = synthetic_episode(4)
    u, v = 100, 120
    lab = label_map(ep.pre_rgb, ep.pre_mask, u, v, quarter * math.pi / 2, 1, LabelConfig(median=0, align="exact"))
    # A source offset (x, y) from the grasp turns by −θ: right stays right at θ=0, down becomes right at θ=π/2.
    c, s = round(math.cos(quarter * math.pi / 2)), round(math.sin(quarter * math.pi / 2))
    Y, X = np.mgrid[0:H, 0:W] - np.array([v, u])[:, None, None]
    sx, sy = u + c * X - s * Y, v + s * X + c * Y
    inside = (0 <= sx) & (sx < W) & (0 <= sy) & (sy < H)
    img = np.empty((H, W, 3), np.uint8)
    img[:] = TABLE_GREY
    img[inside] = ep.pre_rgb[sy[inside], sx[inside]]
    np.testing.assert_array_equal(lab.image, img)
    on = np.zeros((H, W), bool)
    on[inside] = ep.pre_mask[sy[inside], sx[inside]]
    cls = np.where(on, UNLABELED, BACKGROUND)
    cls[v - 3:v + 4, u] = GRASPABLE
    np.testing.assert_array_equal(lab.cls, cls)


def test_background_is_the_median_smoothed_mask():
    mask = _blob_mask()
    speck = np.argwhere(~mask)[0]
    mask[tuple(speck)] = True
    rgb = np.full((H, W, 3), 128, np.uint8)
    vs, us = np.nonzero(_blob_mask())
    u, v = int(us[len(us) // 2]), int(vs[len(vs) // 2])
    smooth = label_map(rgb, mask, u, v, 0.0, 1)
    raw = label_map(rgb, mask, u, v, 0.0, 1, LabelConfig(median=0))
    assert smooth.cls[tuple(speck)] == BACKGROUND and raw.cls[tuple(speck)] == UNLABELED
    want = np.where(cv2.medianBlur(mask.astype(np.uint8), 3) > 0, UNLABELED, BACKGROUND)
    want[v - 3:v + 4, u] = GRASPABLE
    np.testing.assert_array_equal(smooth.cls, want)


def test_segment_is_marked_off_the_mask_too():
    mask = np.zeros((H, W), bool)
    lab = label_map(np.zeros((H, W, 3), np.uint8), mask, 50, 60, 1.0, 0)
    assert (lab.cls == UNGRASPABLE).sum() == 7
    assert (lab.cls == BACKGROUND).sum() == H * W - 7


@pytest.mark.parametrize("v, clipped", [(0, 3), (1, 2), (2, 1), (3, 0), (H - 4, 0), (H - 2, 2), (H - 1, 3)])
def test_grasp_at_the_border_is_clipped_and_flagged_or_refused(v, clipped):
    rgb, mask = np.zeros((H, W, 3), np.uint8), np.ones((H, W), bool)
    lab = label_map(rgb, mask, 10, v, 0.0, 1)
    assert lab.clipped == clipped and (lab.cls == GRASPABLE).sum() == 7 - clipped
    strict = LabelConfig(on_border="raise")
    if clipped:
        with pytest.raises(DataError, match=f"{clipped} of the 7 segment pixels"):
            label_map(rgb, mask, 10, v, 0.0, 1, strict)
    else:
        assert label_map(rgb, mask, 10, v, 0.0, 1, strict).clipped == 0


@pytest.mark.parametrize("kwargs, field", [
    (dict(u=W - 0.5), "outside"), (dict(v=-0.6), "outside"), (dict(u=math.nan), "outside"),
    (dict(angle=math.inf), "angle"), (dict(label=2), "label"),
    (dict(rgb=np.zeros((H, W), np.uint8)), "rgb"), (dict(mask=np.zeros((H, W + 1), bool)), "mask"),
])
def test_bad_inputs_are_refused(kwargs, field):
    args = dict(rgb=np.zeros((H, W, 3), np.uint8), mask=np.zeros((H, W), bool), u=5.0, v=5.0, angle=0.0, label=1)
    with pytest.raises(DataError, match=field):
        label_map(**{**args, **kwargs})


@pytest.mark.parametrize("kwargs", [dict(segment=6), dict(segment=0), dict(w_bg=-1.0), dict(w_pos=math.nan),
                                    dict(median=2), dict(on_border="ignore"), dict(align="round")])
def test_bad_config_is_refused(kwargs):
    with pytest.raises(DataError, match="LabelConfig"):
        LabelConfig(**kwargs)


def test_weights_are_configurable():
    cfg = LabelConfig(w_pos=3.0, w_neg=5.0, w_bg=0.5)
    ep = synthetic_episode(1)
    s = ep.sample()
    for label, w in ((1, 3.0), (0, 5.0)):
        lab = label_map(s.rgb, s.mask, s.u, s.v, s.angle, label, cfg)
        assert set(np.unique(lab.weight)) == {0.0, 0.5, w}


def test_half_pixels_round_up():
    assert [snap(x) for x in (-0.5, 0.49, 0.5, 1.5, 2.5, 2.4999)] == [0, 0, 1, 2, 3, 2]
    lab = label_map(np.zeros((H, W, 3), np.uint8), np.zeros((H, W), bool), 10.5, 20.5, 0.0, 1)
    assert lab.centre == (11, 21)
