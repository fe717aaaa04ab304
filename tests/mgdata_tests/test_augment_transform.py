import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from markers import angle_error, marker_sample, measure
from mgdata.augment import VARIANTS, augment, item, provenance, variants_sheet
from mgdata.errors import DataError
from mgdata.episode.labels import GRASPABLE, UNGRASPABLE, LabelConfig, label_map
from mgdata.episode.records import TrainingSample
from mgdata.episode.schema import CURRENT, validate
from mgdata.episode.synthetic import synthetic_episode

H = W = 224
FAST = settings(max_examples=40, deadline=None)


def _expected(u: float, v: float, angle: float, flip: bool, degrees: float) -> tuple[float, float, float]:
    """Closed form of DESIGN §4's transform: flip rows, then turn counter-clockwise on screen."""
    if flip:
        v, angle = H - 1 - v, -angle
    cx, cy, p = (W - 1) / 2, (H - 1) / 2, math.radians(degrees)
    x, y = u - cx, v - cy
    return cx + x * math.cos(p) + y * math.sin(p), cy - x * math.sin(p) + y * math.cos(p), angle - p


def test_variant_order_and_item_index():
    assert len(VARIANTS) == 22 and len(set(VARIANTS)) == 22
    assert VARIANTS == tuple((k >= 11, k % 11 - 5) for k in range(22))
    assert item(0) == (0, False, -5) and item(5) == (0, False, 0) and item(21) == (0, True, 5)
    n = 6370
    assert item(22 * n - 1) == (n - 1, True, 5) and item(22 * 7 + 16) == (7, True, 0)
    with pytest.raises(DataError, match="indices start at 0"):
        item(-1)


def test_22_variants_are_distinct():
    s = synthetic_episode(2).sample()
    outs = [augment(s, f, d) for f, d in VARIANTS]
    assert len({o.rgb.tobytes() for o in outs}) == 22
    assert len({(round(o.u, 6), round(o.v, 6), round(o.angle, 9)) for o in outs}) == 22
    for o in outs:
        assert o.rgb.dtype == np.uint8 and o.rgb.shape == (H, W, 3)
        assert o.mask.dtype == np.bool_ and o.mask.shape == (H, W) and o.label == s.label
        assert 0 <= o.angle < 2 * math.pi


@FAST
@given(u=st.floats(40, W - 41), v=st.floats(40, H - 41), angle=st.floats(0, 2 * math.pi, exclude_max=True),
       flip=st.booleans(), degrees=st.one_of(st.sampled_from([d for _, d in VARIANTS]), st.floats(-5, 5)))
def test_centre_and_direction_follow_the_image(u, v, angle, flip, degrees):
    out = augment(marker_sample(H, W, u, v, angle), flip, degrees)
    eu, ev, ea = _expected(u, v, angle, flip, degrees)
    assert (out.u, out.v) == (pytest.approx(eu, abs=1e-9), pytest.approx(ev, abs=1e-9))
    assert angle_error(out.angle, ea) < 1e-9
    mu, mv, ma = measure(out.rgb)
    assert math.hypot(mu - out.u, mv - out.v) <= 0.5
    assert angle_error(ma, out.angle) <= 0.5


@FAST
@given(u=st.floats(40, W - 41), v=st.floats(40, H - 41), i=st.integers(0, 15), k=st.integers(0, 21),
       label=st.sampled_from([0, 1]))
def test_label_map_of_a_variant(u, v, i, k, label):
    flip, degrees = VARIANTS[k]
    out = augment(marker_sample(H, W, u, v, i * math.pi / 8, label), flip, degrees)
    for align, residual in (("exact", 0.0), ("bin", -degrees)):
        lab = label_map(out.rgb, out.mask, out.u, out.v, out.angle, out.label, LabelConfig(align=align))
        assert math.degrees(lab.residual) == pytest.approx(residual, abs=1e-9)
        mu, mv, ma = measure(lab.image)
        assert math.hypot(mu - lab.centre[0], mv - lab.centre[1]) <= 0.5
        assert angle_error(ma, lab.residual) <= 0.5
        assert (lab.cls == (GRASPABLE if label else UNGRASPABLE)).sum() == 7


def test_flip_is_exact_and_an_involution():
    s = synthetic_episode(5).sample()
    f = augment(s, True, 0)
    np.testing.assert_array_equal(f.rgb, s.rgb[::-1])
    np.testing.assert_array_equal(f.mask, s.mask[::-1])
    assert (f.u, f.v) == (s.u, H - 1 - s.v) and angle_error(f.angle, -s.angle) < 1e-12
    back = augment(f, True, 0)
    np.testing.assert_array_equal(back.rgb, s.rgb)
    assert (back.u, back.v) == (s.u, s.v) and angle_error(back.angle, s.angle) < 1e-12
    same = augment(s, False, 0)
    np.testing.assert_array_equal(same.rgb, s.rgb)
    assert same.rgb is not s.rgb


def test_rotation_turns_counter_clockwise_on_screen():
    s = marker_sample(H, W, 170.0, (H - 1) / 2, 0.0)
    out = augment(s, False, 90)
    assert out.u == pytest.approx((W - 1) / 2) and out.v == pytest.approx((H - 1) / 2 - (170 - (W - 1) / 2))
    assert angle_error(out.angle, 3 * math.pi / 2) < 1e-9
    assert angle_error(measure(out.rgb)[2], 3 * math.pi / 2) <= 0.5


def test_rotated_in_corners_are_table_and_background():
    s = synthetic_episode(6).sample()
    s = TrainingSample(s.rgb, np.ones_like(s.mask), s.u, s.v, s.angle, s.label)
    out = augment(s, False, 5)
    assert tuple(out.rgb[0, 0]) == (128, 128, 128) and not out.mask[0, 0]
    assert out.mask[H // 2, W // 2]


def test_a_grasp_rotated_out_of_the_image_is_refused():
    s = synthetic_episode(0).sample()
    corner = TrainingSample(s.rgb, s.mask, 0, 0, 0.0, 1)
    assert augment(corner, True, 0).v == H - 1
    with pytest.raises(DataError, match="leaves the 224x224 image"):
        augment(corner, False, 5)
    with pytest.raises(DataError, match="degrees"):
        augment(s, False, 400)


def test_provenance_is_schema_valid():
    doc = provenance(17, "shard-3", True, -4)
    validate("metagrasp.augmented_sample", doc)
    assert doc == {"schema": "metagrasp.augmented_sample", "schema_version": CURRENT["metagrasp.augmented_sample"],
                   "source_episode_id": 17, "source_shard": "shard-3", "flip": True, "degrees": -4.0}
    for bad in ((-1, "s", False, 0), (0, "s", False, 181)):
        with pytest.raises(DataError, match="augmented sample: field"):
            provenance(*bad)


def test_variants_sheet(tmp_path):
    ep = next(e for e in (synthetic_episode(i) for i in range(20)) if e.label == 1)
    path = tmp_path / "sheet.png"
    sheet = variants_sheet(ep.sample(), LabelConfig(), path)
    disk = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(disk, sheet)
    assert sheet.shape[1] == 11 * W + 10 * 4 and sheet.shape[0] > 2 * H
    green = np.all(sheet == (0, 255, 0), axis=-1)
    assert green.sum() >= 22 * 7 and not np.all(sheet == (255, 0, 0), axis=-1).any()


def test_mismatched_rgb_is_refused():
    s = synthetic_episode(0).sample()
    with pytest.raises(DataError, match="does not match"):
        augment(TrainingSample(s.rgb[:-1], s.mask, s.u, s.v, s.angle, s.label), False, 1)


def test_variants_sheet_shows_skipped_variants(tmp_path):
    s = synthetic_episode(0).sample()
    sheet = variants_sheet(TrainingSample(s.rgb, s.mask, 0, 0, 0.0, 1), LabelConfig(), tmp_path / "corner.png")
    skipped, identity = sheet[:H, :W], sheet[:H, 5 * (W + 4):5 * (W + 4) + W]
    assert (skipped == 160).mean() > 0.95 and (identity == 160).mean() < 0.05
