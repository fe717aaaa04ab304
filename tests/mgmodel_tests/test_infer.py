"""16-rotation inference and its pictures (mgmodel.infer); mgmodel's layering."""

import math
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from mgdata.episode.labels import TABLE_GREY
from mgmodel.infer import (Prediction, draw_affordance, predict, prediction_grid, rotate, rotated_batch,
                           save_prediction_grid)
from mgmodel.nets import build_model

pytestmark = pytest.mark.usefixtures("one_thread")


# ---------------------------------------------------------------- inference

class BarNet(nn.Module):
    """A real, hand-weighted detector of horizontal grasps: graspable logit peaks at the centre
    of a bright vertical bar 3 px wide and 11 px long; the other two logits are 0. Replicate
    padding keeps the image border from looking like an edge."""

    def __init__(self, gain: float = 6.0):
        super().__init__()
        self.conv = nn.Conv2d(3, 3, (11, 7), padding=(5, 3), padding_mode="replicate")
        along = 6.0 - np.abs(np.arange(11) - 5.0)  # triangular: a unique peak at the bar centre
        across = np.array([-1, -1, 1, 1, 1, -1, -1], np.float64)
        k = np.outer(along / along.sum(), across) / 3
        with torch.no_grad():
            self.conv.weight.zero_()
            self.conv.bias.zero_()
            self.conv.weight[0] = torch.tensor(k, dtype=torch.float32) * gain

    def forward(self, x):
        return self.conv(x)


class PointNet(nn.Module):
    """Pointwise: graspable logit = 20·brightness − 12, so a bright blob is graspable."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 3, 1)
        with torch.no_grad():
            self.conv.weight.zero_()
            self.conv.bias.zero_()
            self.conv.weight[0, :, 0, 0] = 20 / 3
            self.conv.bias[0] = -12

    def forward(self, x):
        return self.conv(x)


def _bar_image(u: float, v: float, closing: float, size: int = 64) -> np.ndarray:
    """Grey table, a white bar 3 px across the closing direction and 11 px along its normal."""
    yy, xx = np.mgrid[:size, :size].astype(np.float64)
    d = np.array([math.cos(closing), math.sin(closing)])
    a = (xx - u) * d[0] + (yy - v) * d[1]
    b = -(xx - u) * d[1] + (yy - v) * d[0]
    img = np.full((size, size, 3), TABLE_GREY, np.uint8)
    img[(np.abs(a) <= 1.5) & (np.abs(b) <= 5.5)] = 255
    return img


def test_a_vertical_bar_is_a_grasp_at_angle_0_and_at_index_4_once_the_image_turns_90_degrees():
    img = _bar_image(20, 40, 0.0)
    p = predict(BarNet(), img)
    assert p.angle_index % 8 == 0 and (p.u, p.v) == (20, 40)
    turned = np.ascontiguousarray(np.rot90(img))  # counter-clockwise on screen: bar now horizontal
    q = predict(BarNet(), turned)
    assert q.angle_index % 8 == 4 and (q.u, q.v) == (40, 63 - 20)
    assert q.angle == pytest.approx(q.angle_index * math.pi / 8)


@pytest.mark.parametrize("k", [2, 6, 3])
def test_the_predicted_angle_has_the_data_pipelines_sign(k):
    """θ from +x towards +y: k = 2 (down-right) and k = 6 (down-left) are told apart."""
    img = _bar_image(30, 34, k * math.pi / 8)
    p = predict(BarNet(), img)
    assert p.angle_index % 8 == k
    vs, us = np.nonzero(img[..., 0] == 255)
    assert np.hypot(us - p.u, vs - p.v).min() <= 1.0  # on the rasterised bar, near its middle
    assert math.hypot(p.u - 30, p.v - 34) <= 3.0


def test_sixteen_rotations_in_one_batch_equal_sixteen_separate_runs():
    torch.manual_seed(0)
    m = build_model("metagrasp", "small").eval()
    img = (np.random.default_rng(0).random((64, 64, 3)) * 255).astype(np.uint8)
    p = predict(m, img)
    x = torch.from_numpy(img).permute(2, 0, 1).unsqueeze(0).float() / 255
    grey = torch.tensor(TABLE_GREY, dtype=torch.float32) / 255
    with torch.no_grad():
        for k in range(16):
            a = torch.tensor([k * math.pi / 8])
            probs = torch.softmax(m(rotate(x, a, grey)), 1)
            back = rotate(probs, -a)[0].numpy()
            np.testing.assert_allclose(p.maps[k], back, atol=2e-5)
    q = predict(m, img, batch_size=3)
    np.testing.assert_allclose(q.maps, p.maps, atol=2e-5)
    assert (q.u, q.v, q.angle_index) == (p.u, p.v, p.angle_index)
    g = p.maps[:, 0]
    assert p.score == pytest.approx(float(g.max())) and g[p.angle_index, p.v, p.u] == g.max()


def test_rotation_matches_cv2_with_the_data_pipelines_angle():
    """labels.py turns a sample with cv2.getRotationMatrix2D(c, +degrees(θ)); so must inference."""
    yy, xx = np.mgrid[:64, :64]
    img = np.stack([128 + 60 * np.sin(xx / 6.0), 128 + 60 * np.cos(yy / 5.0), 100 + xx + 0 * yy], -1).astype(np.uint8)
    batch = (rotated_batch(img).permute(0, 2, 3, 1).numpy() * 255)
    inner = (xx - 31.5) ** 2 + (yy - 31.5) ** 2 < 28 ** 2
    for k in (1, 3, 5):
        ok = cv2.warpAffine(img, cv2.getRotationMatrix2D((31.5, 31.5), 22.5 * k, 1.0), (64, 64)).astype(float)
        wrong = cv2.warpAffine(img, cv2.getRotationMatrix2D((31.5, 31.5), -22.5 * k, 1.0), (64, 64)).astype(float)
        assert np.abs(batch[k] - ok)[inner].mean() < 1.0
        assert np.abs(batch[k] - wrong)[inner].mean() > 10.0
    corner = batch[2][0, 0]
    np.testing.assert_allclose(corner, TABLE_GREY, atol=0.01)  # area rotated in is table grey


def test_maps_rotated_back_align_with_the_input():
    yy, xx = np.mgrid[:64, :64]
    blob = np.exp(-((xx - 44) ** 2 + (yy - 20) ** 2) / (2 * 3.0 ** 2))
    img = np.repeat((128 + 127 * blob)[..., None], 3, -1).astype(np.uint8)
    p = predict(PointNet(), img)
    seen = (xx - 31.5) ** 2 + (yy - 31.5) ** 2 < 31 ** 2  # inside the image at every orientation
    for k in range(16):
        g = np.clip(p.maps[k, 0] - 0.2, 0, None)
        cu, cv = (g * xx).sum() / g.sum(), (g * yy).sum() / g.sum()
        assert math.hypot(cu - 44, cv - 20) < 0.3, k
        np.testing.assert_allclose(p.maps[k, 0][seen], p.maps[0, 0][seen], atol=0.06)
    assert p.maps[2, :, 0, 0].sum() == 0  # a corner orientation 2 never saw: zeros, never chosen


def test_predict_runs_in_eval_mode_restores_the_mode_and_can_skip_maps():
    torch.manual_seed(0)
    m = build_model("metagrasp", "small")
    with torch.no_grad():  # running statistics unlike any one batch's, so the two modes differ
        for bn in (x for x in m.modules() if isinstance(x, nn.BatchNorm2d)):
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.5, 2.0)
    img = (np.random.default_rng(1).random((32, 32, 3)) * 255).astype(np.uint8)
    ref = predict(m.eval(), img)
    p = predict(m.train(), img)
    assert m.training
    np.testing.assert_allclose(p.maps, ref.maps, atol=1e-6)
    q = predict(m, img, return_maps=False)
    assert q.maps is None and (q.u, q.v, q.angle_index) == (ref.u, ref.v, ref.angle_index)


def test_predict_skips_excluded_grasps_and_reports_their_true_score():
    torch.manual_seed(0)
    m = build_model("metagrasp", "small")
    img = (np.random.default_rng(2).random((32, 32, 3)) * 255).astype(np.uint8)
    ref = predict(m, img)
    exclude = np.zeros((16, 32, 32), bool)
    exclude[ref.angle_index, ref.v, ref.u] = True
    p = predict(m, img, exclude=exclude)
    assert (p.u, p.v, p.angle_index) != (ref.u, ref.v, ref.angle_index)
    g = ref.maps[:, 0].copy()
    g[ref.angle_index, ref.v, ref.u] = -1
    assert p.score == pytest.approx(float(g.max()), abs=1e-6) and p.score <= ref.score
    everything = predict(m, img, exclude=np.ones((16, 32, 32), bool))  # nothing left: the plain best
    assert (everything.u, everything.v, everything.angle_index) == (ref.u, ref.v, ref.angle_index)
    with pytest.raises(ValueError, match="exclude"):
        predict(m, img, exclude=np.zeros((16, 8, 8), bool))


class UpsideDown(nn.Module):
    """``model`` seeing each input flipped along its rows, its maps flipped back."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, x):
        return self.model(x.flip(2)).flip(2)


def test_flip_tta_averages_each_rotations_maps_with_those_of_the_image_upside_down():
    torch.manual_seed(0)
    m = build_model("metagrasp", "small").eval()
    img = (np.random.default_rng(3).random((32, 32, 3)) * 255).astype(np.uint8)
    plain, upside_down = predict(m, img), predict(UpsideDown(m), img)
    flip = predict(m, img, tta="flip")
    assert not np.allclose(plain.maps, upside_down.maps, atol=1e-3)  # an untrained net is not flip-invariant
    np.testing.assert_allclose(flip.maps, (plain.maps + upside_down.maps) / 2, atol=1e-5)  # turning back is linear
    g = flip.maps[:, 0]
    assert (flip.angle_index, flip.v, flip.u) == np.unravel_index(int(np.argmax(g)), g.shape)
    np.testing.assert_allclose(predict(m, img, tta="flip", batch_size=4).maps, flip.maps, atol=1e-6)
    with pytest.raises(ValueError, match="tta"):
        predict(m, img, tta="mirror")


# ---------------------------------------------------------------- pictures

def test_draw_affordance_uses_the_paper_colours_and_draws_the_grasp():
    img = np.full((48, 48, 3), 128, np.uint8)
    maps = np.zeros((3, 48, 48), np.float32)
    maps[0, :, :16], maps[1, :, 16:32], maps[2, :, 32:] = 1, 1, 1
    plain = draw_affordance(img, maps)
    assert plain.dtype == np.uint8 and plain.shape == img.shape
    assert np.argmax(plain[5, 5]) == 1 and np.argmax(plain[5, 24]) == 0 and np.argmax(plain[5, 40]) == 2
    drawn = draw_affordance(img, maps, (24, 30, 0.0), length_px=20)
    changed = np.any(drawn != plain, -1)
    assert changed[30, 16] and changed[30, 32] and not changed[20, 24] and not changed[40, 24]
    assert tuple(drawn[30, 24]) == (255, 255, 255)
    turned = np.any(draw_affordance(img, maps, (24, 30, math.pi / 2), length_px=20) != plain, -1)
    assert turned[20, 24] and turned[40, 24] and not turned[30, 16]


def test_prediction_grid_png_holds_16_tiles_and_frames_the_choice(tmp_path):
    img = _bar_image(20, 40, 0.0, size=48)
    p = predict(BarNet(), img)
    path = save_prediction_grid(tmp_path / "sub" / "grid.png", img, p)
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert back.shape == (4 * 52, 4 * 52, 3)
    np.testing.assert_array_equal(back, prediction_grid(img, p))
    r, c = divmod(p.angle_index, 4)
    assert tuple(back[r * 52, c * 52]) == (255, 220, 0)
    with pytest.raises(ValueError, match="prediction has no maps"):
        prediction_grid(img, Prediction(0, 0, 0, 0.0, 0.0, None))


# ---------------------------------------------------------------- layering

def test_mgmodel_never_imports_mgrobot():
    code = ("import sys, mgmodel.nets, mgmodel.loss, mgmodel.infer, mgmodel.metrics; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'mgrobot'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]"
