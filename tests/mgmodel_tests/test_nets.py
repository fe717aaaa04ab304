"""The networks, the loss and the metrics (mgmodel.nets, loss, metrics) on tiny inputs."""

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from mgmodel.loss import affordance_loss, model_loss
from mgmodel.metrics import AffordanceMetrics, class_counts, grasp_point_hits
from mgmodel.nets import ARCHS, PRESETS, AffordanceNet, MAGNet, ModelConfig, build_model, count_parameters

pytestmark = pytest.mark.usefixtures("one_thread")


# ---------------------------------------------------------------- networks

@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("preset", PRESETS)
def test_every_arch_and_preset_gives_full_resolution_logits(arch, preset):
    torch.manual_seed(0)
    m = build_model(arch, preset).eval()
    with torch.no_grad():
        y = m(torch.rand(2, 3, 64, 64))
    assert y.shape == (2, 3, 64, 64) and y.dtype == torch.float32 and torch.isfinite(y).all()


def test_sizes_that_are_not_multiples_of_16_come_back_at_input_size():
    m = build_model("metagrasp", "small").eval()
    with torch.no_grad():
        assert m(torch.rand(1, 3, 72, 56)).shape == (1, 3, 72, 56)
        assert build_model("mag", "small").eval()(torch.rand(1, 3, 72, 56)).shape == (1, 3, 72, 56)


def test_full_preset_is_a_resnet50_at_output_stride_16_with_a_batchnorm_free_head():
    m = build_model("metagrasp", "full")
    # torchvision's resnet50 without its fc layer has exactly 23,508,032 parameters.
    assert count_parameters(m.encoder) == 23_508_032
    with torch.no_grad():
        f = m.encoder.eval()(torch.rand(1, 3, 288, 288))
    assert f.shape == (1, 2048, 18, 18)
    head = list(m.decoder.modules()) + list(m.refine.modules())
    assert not any(isinstance(x, nn.BatchNorm2d) for x in head)
    assert [c.out_channels for c in m.decoder] == [512, 256, 128, 64]
    assert m.refine.kernel_size == (5, 5) and m.refine.out_channels == 3


def test_mag_output_is_a_bilinear_upsampling_of_an_eighth_resolution_map():
    m = build_model("mag", "small").eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        coarse = m.coarse(x)
        full = m(x)
    assert coarse.shape == (1, 3, 8, 8)
    assert torch.allclose(full, F.interpolate(coarse, size=(64, 64), mode="bilinear", align_corners=False))


def test_mag_background_loss_switch_sets_the_class_scale():
    assert MAGNet("small", background_loss=False).config.class_scale == (1.0, 1.0, 0.0)
    assert MAGNet("small", background_loss=True).config.class_scale == (1.0, 1.0, 1.0)
    assert build_model("mag").background_loss is False and build_model("mag-bg").background_loss is True
    assert AffordanceNet("small").config.class_scale == (1.0, 1.0, 1.0)


def test_config_round_trips_through_json_and_rebuilds_the_same_network():
    cfg = ModelConfig.from_preset("small", "mag-bg", input_noise=0.01)
    back = ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    a, b = cfg.build(), back.build()
    b.load_state_dict(a.state_dict(), strict=True)
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(a.eval()(x), b.eval()(x))


def test_imagenet_normalisation_happens_inside_the_network():
    m = build_model("metagrasp", "small").eval()
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    x = torch.rand(1, 3, 32, 32)
    assert torch.allclose(m.normalise(x), (x - mean) / std)
    with torch.no_grad():
        y = m(x)
        m.mean.zero_()
        m.std.fill_(1.0)
        assert not torch.allclose(m(x), y, atol=1e-3)


def test_input_noise_is_applied_in_training_only():
    torch.manual_seed(0)
    m = build_model("metagrasp", "small", input_noise=0.05)
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        m.eval()
        assert torch.equal(m(x), m(x))
        m.train()
        assert not torch.equal(m(x), m(x))


# ---------------------------------------------------------------- loss

def _hand_case():
    """One 2×2 image: pixels A, B / C, D (row-major)."""
    logits = torch.tensor([[[0.0, 0.0], [0.0, 5.0]],
                           [[0.0, math.log(3)], [0.0, -5.0]],
                           [[0.0, 0.0], [math.log(8), 0.0]]]).unsqueeze(0)
    target = torch.tensor([[[0, 1], [2, 255]]])
    weight = torch.tensor([[[120.0, 120.0], [0.1, 0.0]]])
    return logits, target, weight


def test_loss_matches_the_hand_computed_2x2_case():
    logits, target, weight = _hand_case()
    # A: logits (0, 0, 0), class 0      p = 1/3      CE = ln 3   = 1.0986123 × 120 = 131.83348
    # B: logits (0, ln 3, 0), class 1   p = 3/5      CE = −ln 0.6 = 0.5108256 × 120 =  61.29907
    # C: logits (0, 0, ln 8), class 2   p = 8/10     CE = −ln 0.8 = 0.2231436 × 0.1 =   0.02231
    # D: unlabeled (255), weight 0                                                    0
    total = 131.83348 + 61.29907 + 0.0223144  # = 193.15486
    assert affordance_loss(logits, target, weight, reduction="sum").item() == pytest.approx(total, rel=1e-6)
    assert affordance_loss(logits, target, weight).item() == pytest.approx(total / 12, rel=1e-6)  # B·H·W·3 = 12
    assert affordance_loss(logits, target, weight, reduction="labeled").item() == pytest.approx(total / 3, rel=1e-6)
    assert affordance_loss(logits, target, weight, reduction="weight").item() == pytest.approx(total / 240.1, rel=1e-6)


def test_loss_clips_probabilities_like_the_official_release():
    logits = torch.tensor([10.0, 0.0, 0.0]).view(1, 3, 1, 1).requires_grad_()
    target, weight = torch.zeros(1, 1, 1, dtype=torch.long), torch.ones(1, 1, 1)
    # p = e¹⁰ / (e¹⁰ + 2) = 0.99991 > 0.999 → −ln 0.999 = 0.0010005, and no gradient.
    loss = affordance_loss(logits, target, weight, reduction="sum")
    assert loss.item() == pytest.approx(-math.log(0.999), rel=1e-6)
    loss.backward()
    assert torch.count_nonzero(logits.grad) == 0
    wrong = torch.tensor([0.0, 10.0, 10.0]).view(1, 3, 1, 1)  # p = 2.3e-5 < 0.001 → capped at −ln 0.001
    assert affordance_loss(wrong, target, weight, reduction="sum").item() == pytest.approx(-math.log(1e-3), rel=1e-6)
    assert affordance_loss(wrong, target, weight, reduction="sum", clip=None).item() > 10


def test_loss_without_clip_equals_torch_weighted_cross_entropy():
    torch.manual_seed(1)
    logits = torch.randn(2, 3, 5, 6)
    target = torch.randint(0, 3, (2, 5, 6))
    target[0, 1:3, 2:4] = 255
    weight = torch.rand(2, 5, 6) * (target != 255)
    ce = F.cross_entropy(logits, target, ignore_index=255, reduction="none")
    expect = (weight * ce).sum()
    got = affordance_loss(logits, target, weight, reduction="sum", clip=None)
    assert torch.allclose(got, expect, rtol=1e-5)


def test_unlabeled_pixels_get_no_gradient_even_with_a_stray_weight():
    torch.manual_seed(2)
    logits = torch.randn(1, 3, 4, 4, requires_grad=True)
    target = torch.randint(0, 3, (1, 4, 4))
    target[0, 0, :] = 255
    weight = torch.full((1, 4, 4), 120.0)
    weight[0, 1, :] = 0.0  # labeled but weight 0 (what the pipeline gives unlabeled pixels)
    affordance_loss(logits, target, weight, clip=None).backward()
    g = logits.grad.abs().sum(1)[0]
    assert torch.all(g[0] == 0) and torch.all(g[1] == 0)
    assert torch.all(g[2:] > 0)


def test_mag_without_background_loss_ignores_background_pixels():
    torch.manual_seed(3)
    m = build_model("mag", "small")
    logits = torch.randn(1, 3, 4, 4, requires_grad=True)
    target = torch.tensor([[[0, 1, 2, 2]] * 4])
    weight = torch.tensor([[[120.0, 120.0, 0.1, 0.1]] * 4])
    model_loss(m, logits, target, weight).backward()
    g = logits.grad.abs().sum(1)[0]
    assert torch.all(g[:, 2:] == 0) and torch.all(g[:, :2] > 0)
    logits.grad = None
    model_loss(build_model("mag-bg", "small"), logits, target, weight).backward()
    assert torch.all(logits.grad.abs().sum(1)[0] > 0)


def _bar_batch(n=2, size=64, seed=0):
    """Each image: a vertical bar (its horizontal grasp positive) and a horizontal bar (negative);
    the 7-pixel segment at each bar centre labeled, the rest of the bars unlabeled."""
    rng = np.random.default_rng(seed)
    imgs = np.full((n, size, size, 3), 128, np.uint8)
    cls = np.full((n, size, size), 2, np.int64)
    for i in range(n):
        for vertical, label in ((True, 0), (False, 1)):
            while True:
                cx, cy = (int(a) for a in rng.integers(12, size - 12, 2))
                x0, x1, y0, y1 = (cx - 3, cx + 4, cy - 10, cy + 11) if vertical else (cx - 10, cx + 11, cy - 3, cy + 4)
                if (cls[i, y0 - 2:y1 + 2, x0 - 2:x1 + 2] == 2).all():
                    break
            imgs[i, y0:y1, x0:x1] = (200, 60, 40)
            cls[i, y0:y1, x0:x1] = 255
            cls[i, cy - 3:cy + 4, cx] = label
    weight = np.choose(np.where(cls == 255, 3, cls), [120.0, 120.0, 0.1, 0.0]).astype(np.float32)
    x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 255
    return x, torch.from_numpy(cls), torch.from_numpy(weight)


def test_small_net_learns_the_vertical_bar_toy():
    torch.manual_seed(0)
    x, target, weight = _bar_batch()
    m = build_model("metagrasp", "small")
    opt = torch.optim.Adam(m.parameters(), 1e-3)
    losses = []
    for _ in range(100):
        loss = affordance_loss(m(x), target, weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.1 * np.mean(losses[:5])
    with torch.no_grad():
        hits, counted = grasp_point_hits(m.eval()(x), target, radius=1)
    assert counted == 2 and hits == 2


# ---------------------------------------------------------------- metrics

def test_class_counts_and_grasp_point_precision_by_hand():
    target = torch.tensor([[[0, 1, 2], [2, 255, 2]],
                           [[1, 2, 2], [2, 2, 2]]])
    pred = torch.tensor([[[0, 0, 2], [1, 0, 2]],
                         [[1, 2, 2], [2, 2, 0]]])
    logits = F.one_hot(pred, 3).permute(0, 3, 1, 2).float() * 5
    logits[0, 0, 0, 0] = 9  # sample 0: most graspable pixel is (0, 0), labeled graspable → hit
    correct, total = class_counts(logits, target)
    assert total.tolist() == [1, 2, 8] and correct.tolist() == [1, 1, 6]
    assert grasp_point_hits(logits, target) == (1, 1)  # sample 1 has no positive pixel: not counted
    target[0, 0, 0] = 2
    target[0, 1, 1] = 0  # positive now at (1, 1); argmax (0, 0) is 1 px away
    assert grasp_point_hits(logits, target) == (0, 1)
    assert grasp_point_hits(logits, target, radius=1) == (1, 1)
    meter = AffordanceMetrics()
    meter.update(logits, target)
    out = meter.compute()
    assert out["grasp_point_precision"] == 0.0 and out["acc_ungraspable"] == 0.5


def test_metrics_report_nan_when_nothing_was_counted():
    out = AffordanceMetrics().compute()
    assert all(math.isnan(v) for v in out.values())
