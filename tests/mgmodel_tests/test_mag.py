"""MAG's label maps and loss on a hand-made example, against the formulation they reproduce.

Zeng et al. 2018's parallel-jaw trainer (the arc-robot-vision release: ``processLabels.m``,
``model.lua``) labels a pixel good grasp, bad grasp or unlabeled, and trains a per-pixel softmax
cross-entropy whose class weights are (1, 1, 0): only the labeled grasp pixels carry loss, the
unlabeled ones (table included) none, and the loss is the mean over the labeled pixels (Torch's
weighted spatial cross-entropy divides by the summed weight of the targets). MetaGrasp's Fig. 6b
variant (``mag-bg``) keeps the background's loss at the paper's 0.1 against 120 (eq. 9).
Each expectation below is computed independently: by hand in numpy, and by
``torch.nn.functional.cross_entropy`` with class weights, the library's own weighted mean.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mgdata.episode.labels import BACKGROUND, GRASPABLE, UNGRASPABLE, UNLABELED, label_map
from mgmodel.infer import predict
from mgmodel.loss import affordance_loss, model_loss
from mgmodel.nets import ModelConfig, build_model
from mgmodel.trainer import TrainConfig

H = W = 32


def _scene(label: int):
    """A 10×10 object on a grey table, grasped at its centre closing along +x (no rotation)."""
    rgb = np.full((H, W, 3), 128, np.uint8)
    mask = np.zeros((H, W), bool)
    mask[11:21, 11:21] = True
    rgb[mask] = (200, 60, 60)
    return label_map(rgb, mask, 16.0, 16.0, 0.0, label)


@pytest.mark.parametrize("label, cls", [(1, GRASPABLE), (0, UNGRASPABLE)])
def test_the_label_map_labels_the_seven_finger_line_pixels_and_mag_weighs_only_them(label, cls):
    lab = _scene(label)
    segment = np.zeros((H, W), bool)
    segment[13:20, 16] = True  # the official 7 pixels, centred on the grasp, across the closing direction
    assert (lab.cls[segment] == cls).all()
    inside = np.zeros((H, W), bool)
    inside[11:21, 11:21] = True
    inside[[11, 11, 20, 20], [11, 20, 11, 20]] = False  # the 3×3 median smoothing takes the corners off
    assert (lab.cls[inside & ~segment] == UNLABELED).all()
    assert (lab.cls[~inside] == BACKGROUND).all()
    mag = torch.as_tensor(ModelConfig.from_preset("small", "mag").class_scale)
    effective = torch.from_numpy(lab.weight) * mag[torch.from_numpy(np.where(lab.cls == UNLABELED, 0, lab.cls)).long()]
    assert torch.equal(effective > 0, torch.from_numpy(segment))  # Zeng: only the labeled grasp pixels
    assert torch.unique(effective[effective > 0]).numel() == 1  # with one weight


def _batch(seed: int = 0):
    labs = [_scene(1), _scene(0)]
    target = torch.from_numpy(np.stack([lab.cls for lab in labs])).long()
    weight = torch.from_numpy(np.stack([lab.weight for lab in labs]))
    logits = torch.randn(2, 3, H, W, generator=torch.Generator().manual_seed(seed)) * 3
    return logits, target, weight


def _by_hand_batch(logits: torch.Tensor, target: torch.Tensor, class_weight: dict[int, float]) -> float:
    """The batch's weighted mean: every labeled pixel of every image counts once."""
    z = logits.double().numpy()
    num = den = 0.0
    for i in range(len(z)):
        cls = target[i].numpy()
        w = np.vectorize(lambda k: class_weight.get(int(k), 0.0))(cls)
        zz = z[i] - z[i].max(0, keepdims=True)
        logp = zz - np.log(np.exp(zz).sum(0, keepdims=True))
        picked = np.take_along_axis(logp, np.where(cls == UNLABELED, 0, cls)[None], 0)[0]
        num += float(-(w * picked).sum())
        den += float(w.sum())
    return num / den


@pytest.mark.parametrize("seed", [0, 1])
def test_mag_loss_is_zengs_mean_cross_entropy_over_the_labeled_grasp_pixels(seed):
    logits, target, weight = _batch(seed)
    ours = model_loss(build_model("mag", "small"), logits, target, weight, "weight", clip=None)
    hand = _by_hand_batch(logits, target, {GRASPABLE: 1.0, UNGRASPABLE: 1.0})
    torch_ref = F.cross_entropy(logits, torch.where(target == BACKGROUND, UNLABELED, target),
                                weight=torch.tensor([1.0, 1.0, 0.0]), ignore_index=UNLABELED)
    assert float(ours) == pytest.approx(hand, rel=1e-5)
    assert float(ours) == pytest.approx(float(torch_ref), rel=1e-5)


def test_mag_bg_loss_weighs_the_table_at_the_papers_0_1_against_120():
    logits, target, weight = _batch(2)
    ours = model_loss(build_model("mag-bg", "small"), logits, target, weight, "weight", clip=None)
    hand = _by_hand_batch(logits, target, {GRASPABLE: 120.0, UNGRASPABLE: 120.0, BACKGROUND: 0.1})
    torch_ref = F.cross_entropy(logits, target, weight=torch.tensor([120.0, 120.0, 0.1]), ignore_index=UNLABELED)
    assert float(ours) == pytest.approx(hand, rel=1e-5)
    assert float(ours) == pytest.approx(float(torch_ref), rel=1e-5)
    assert float(affordance_loss(logits, target, weight, (1, 1, 1), "weight", None)) == pytest.approx(hand, rel=1e-5)


def test_mag_inference_never_picks_in_the_band_its_coarse_maps_compute_over_padding():
    """Untrained, MAG's argmax sits on the image edge about a third of the time (tools/mag_diagnose.py);
    with the official release's valid mask, no map within one 1/8 cell of an edge can be chosen."""
    torch.manual_seed(0)
    mag, net = build_model("mag", "small"), build_model("metagrasp", "small")
    image = np.full((64, 64, 3), 128, np.uint8)
    image[20:44, 28:36] = (200, 60, 60)
    pred = predict(mag, image)
    edge = mag.edge_px
    assert edge == 8
    assert edge <= min(pred.u, pred.v, 63 - pred.u, 63 - pred.v)
    band = np.ones((64, 64), bool)
    band[edge:-edge, edge:-edge] = False
    assert (pred.maps[:, :, band] == 0).all() and (pred.maps[:, :, ~band].max(axis=(0, 1)) > 0).mean() > 0.5
    mag.edge_px = 0  # the same network without the mask: maps reach the edge
    assert (predict(mag, image).maps[0, :, band] > 0).all()
    assert not hasattr(net, "edge_px") or net.edge_px == 0  # the metagrasp network's maps are untouched


def test_a_mag_run_defaults_to_zengs_normalisation_and_metagrasp_keeps_the_official_one():
    def run(**kw):
        return TrainConfig(out="run", data=("d.zarr",), **kw)

    assert run(arch="mag").resolved().reduction == "weight"
    assert run(arch="mag-bg").resolved().reduction == "weight"
    assert run(arch="metagrasp").resolved().reduction == "official"
    assert run().resolved().reduction == "official"
    assert run(arch="mag-bg", reduction="official").resolved().reduction == "official"  # asked for: kept
    old = run(arch="mag-bg", reduction="official").resolved().to_dict()
    assert run(arch="mag-bg").resolved(old).reduction == "official"  # a resumed run keeps its checkpoint's
