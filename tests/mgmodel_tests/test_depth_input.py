"""The network may see depth: the one preprocessing (mgmodel.depth), depth moving with the image
under the 22x augmentation and the label map's rotation, shards with depth through the loader and
a materialized augmented shard, and each input trained for a few real steps, checkpointed and
predicted from through the CLI."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from helpers import write_shard
from markers import GREY, angle_error, marker_sample, measure
from metagrasp.cli import main
from mgdata.augment import VARIANTS, AugmentedShard, AugmentedView, augment, augment_depth, materialize
from mgdata.errors import DataError
from mgdata.episode.labels import LabelConfig, label_map
from mgdata.episode.synthetic import synthetic_episode
from mgdata.episode.synthetic_depth import depth_of
from mgdata.verbs.validate import validate_path
from mgmodel.checkpoint import load_checkpoint, load_model
from mgmodel.depth import fill_values, height_image, pad_depth
from mgmodel.infer import predict
from mgmodel.loader import GraspDataset, open_training_data
from mgmodel.loader.decode import align
from mgmodel.nets import ModelConfig
from runs import FAST, SIZE, one_line

TABLE = 0.75
H = W = 96


def depth_shards(root, n: int = 24) -> list[str]:
    """Two shards of ``n`` synthetic episodes each, every one with its pre-grasp and post depth (holes included)."""
    paths = []
    for k in range(2):
        rng = np.random.default_rng(k)
        eps = [synthetic_episode(i, seed=3, size=SIZE, traj_len=2, shard=f"shard-{k:03d}")
               for i in range(n * k, n * (k + 1))]
        eps = [dataclasses.replace(e, depth=depth_of(e.pre_mask, rng), post_depth=depth_of(e.post_mask, rng))
               for e in eps]
        path = str(root / f"shard-{k:03d}.zarr")
        write_shard(path, eps, SIZE, has_depth=True)
        paths.append(path)
    return paths


@pytest.fixture(scope="module")
def with_depth(tmp_path_factory):
    return depth_shards(tmp_path_factory.mktemp("depth"))


# ---- the preprocessing


def test_height_image_fills_holes_from_their_surroundings():
    mask = np.zeros((64, 64), bool)
    mask[20:40, 20:40] = True
    d = depth_of(mask, np.random.default_rng(0))
    assert (d == 0).sum() > 20  # the sensor's holes are there
    h = height_image(d)
    assert h.dtype == np.float32 and h.shape == d.shape and np.isfinite(h).all()
    valid = d > 0
    np.testing.assert_allclose(h[valid], (TABLE - d)[valid], atol=1e-6)  # relative to the median: the table
    assert np.abs(h[~mask & ~valid]).max() < 0.04  # a hole never reads as a spike towards the camera
    assert np.abs(h[25:35, 25:35] - 0.04).max() < 1e-6  # inside the object: its height
    assert not height_image(np.zeros((8, 8), np.float32)).any()  # nothing seen: flat table
    nan = d.copy()
    nan[0, 0] = np.nan
    assert np.isfinite(height_image(nan)).all()


def test_padding_reads_as_the_table():
    d = depth_of(np.pad(np.ones((10, 10), bool), 11), np.random.default_rng(1))
    padded = pad_depth(d, 48, (8, 8))
    h = height_image(padded)
    assert np.abs(h[:8]).max() < 1e-6 and np.abs(h[-8:]).max() < 1e-6
    assert fill_values("rgbd")[3] == 0.0 and fill_values("depth") == (0.0,)


# ---- depth moves with the image


def depth_marker(sample) -> tuple[np.ndarray, np.ndarray]:
    """The marker's two channels (line, blob) as two depth images: heights above the table."""
    e = sample.rgb.astype(np.float32) - GREY
    return (np.float32(TABLE) - e[..., 0] / 1000).astype(np.float32), \
        (np.float32(TABLE) - e[..., 1] / 1000).astype(np.float32)


def measure_depth(line: np.ndarray, blob: np.ndarray) -> tuple[float, float, float]:
    heights = [np.where(d > 0, TABLE - d, 0) * 1000 for d in (line, blob)]
    return measure(np.stack([GREY + heights[0], GREY + heights[1], np.full_like(heights[0], GREY)], -1))


@settings(max_examples=25, deadline=None)
@given(u=st.floats(30, W - 31), v=st.floats(30, H - 31), angle=st.floats(0, 2 * math.pi, exclude_max=True),
       variant=st.sampled_from(VARIANTS))
def test_depth_marker_moves_with_the_grasp_as_the_image_does(u, v, angle, variant):
    s = marker_sample(H, W, u, v, angle)
    line, blob = depth_marker(s)
    line[2:6, 2:6] = 0  # a hole in a corner, far from the marker
    out = augment(s, *variant)
    moved = [augment_depth(d, *variant) for d in (line, blob)]
    mu, mv, ma = measure_depth(*moved)
    iu, iv, ia = measure(out.rgb)
    assert math.hypot(mu - out.u, mv - out.v) <= 0.5 and math.hypot(mu - iu, mv - iv) <= 0.5
    assert angle_error(ma, out.angle) <= 1.5 and angle_error(ma, ia) <= 1.5  # nearest: ±½ px per pixel
    # nearest neighbour: every value is one the sensor gave, a hole stays exactly 0 and never blends
    assert set(np.unique(moved[0])) <= set(np.unique(line)) | {0.0}
    if variant[1] == 0:
        assert (moved[0] == 0).sum() == 16


@settings(max_examples=15, deadline=None)
@given(u=st.floats(30, W - 31), v=st.floats(30, H - 31), angle=st.floats(0, 2 * math.pi, exclude_max=True),
       exact=st.booleans())
def test_heights_turn_with_the_label_map(u, v, angle, exact):
    s = marker_sample(H, W, u, v, angle)
    cfg = LabelConfig(align="exact" if exact else "bin")
    lab = label_map(s.rgb, s.mask, s.u, s.v, s.angle, s.label, cfg)
    line, blob = (align(height_image(d), s.u, s.v, s.angle, cfg) for d in depth_marker(s))
    mu, mv, ma = measure_depth(TABLE - line, TABLE - blob)
    iu, iv, ia = measure(lab.image)
    assert math.hypot(mu - iu, mv - iv) <= 0.3 and angle_error(ma, ia) <= 0.5
    assert math.hypot(mu - lab.centre[0], mv - lab.centre[1]) <= 0.5


# ---- the loader


def test_loader_items_carry_aligned_heights(with_depth):
    ds = GraspDataset(with_depth, augment="random", depth=True, batch_size=8, image_dtype="uint8",
                      targets="compact")
    batch = next(iter(ds))
    assert batch["depth"].dtype == torch.float32 and batch["depth"].shape == (8, SIZE, SIZE)
    d = batch["depth"].numpy()
    assert np.isfinite(d).all() and d.max() > 0.03 and d.min() > -0.02  # object heights, holes filled
    plain = GraspDataset(with_depth, batch_size=8)
    assert "depth" not in next(iter(plain))  # colour only unless asked


def test_shard_without_depth_is_refused_by_name(shards, with_depth):
    with pytest.raises(DataError, match=rf"{shards[0]}: the shard carries no depth"):
        open_training_data(shards, input="rgbd")
    with pytest.raises(DataError, match="no depth"):
        GraspDataset([shards[0]], depth=True)


def test_materialized_shard_carries_depth_as_the_lazy_view(with_depth, tmp_path):
    variants = [(False, 0), (True, 3)]  # a flip and a rotation: two of the 22, for a fast test
    view = AugmentedView(with_depth, variants)
    dst = tmp_path / "aug.zarr"
    materialize(with_depth, dst, block=64, workers=1, progress=False, variants=variants)
    shard = AugmentedShard(dst)
    assert shard.attrs["has_depth"] and "depth" in shard.attrs["arrays"]
    for j in (0, 17, len(view) // 2, len(view) - 1):
        np.testing.assert_array_equal(shard.depth(j), view.depth(j))
    batch = next(iter(GraspDataset([str(dst)], depth=True, batch_size=4)))
    assert batch["depth"].shape == (4, SIZE, SIZE)
    assert validate_path(str(dst)).ok
    chunk = next(p for p in sorted((dst / "depth" / "c").rglob("*")) if p.is_file())
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x80
    chunk.write_bytes(bytes(data))
    report = validate_path(str(dst))
    assert not report.ok and any(line.startswith("depth samples") for line in report.damaged), report.line()


# ---- train, checkpoint, predict


def test_old_checkpoints_read_as_rgb():
    d = ModelConfig.from_preset("small").to_dict()
    assert d.pop("input") == "rgb"
    assert ModelConfig.from_dict(d).input == "rgb"
    with pytest.raises(DataError, match="ModelConfig.input"):
        ModelConfig(input="thermal")


@pytest.mark.parametrize("seen", ["rgbd", "depth"])
def test_each_input_trains_checkpoints_and_predicts(seen, with_depth, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--data", *with_depth, "--out", str(out), *FAST, "--steps", "2", "--augment",
                 "--input", seen, "--threads", "1"]) == 0
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["model_config"].input == seen and ckpt["train_config"]["input"] == seen
    model, _ = load_model(out / "last.pt")
    assert model.encoder.stem[0].in_channels == {"rgbd": 4, "depth": 1}[seen]
    e = synthetic_episode(99, seed=3, size=SIZE, traj_len=2)
    depth = depth_of(e.pre_mask, np.random.default_rng(5))
    with pytest.raises(DataError, match="needs the depth image"):
        predict(model, e.pre_rgb)
    p = predict(model, e.pre_rgb, depth=depth, return_maps=False)
    assert 0 <= p.u < SIZE and 0 <= p.v < SIZE
    image, npy, png = tmp_path / "in.png", tmp_path / "d.npy", tmp_path / "d.png"
    cv2.imwrite(str(image), cv2.cvtColor(e.pre_rgb, cv2.COLOR_RGB2BGR))
    np.save(npy, depth)
    cv2.imwrite(str(png), np.round(depth * 1000).astype(np.uint16))
    capsys.readouterr()
    for f in (npy, png):  # metres or millimetres: the same depth, the same grasp
        assert main(["predict", str(image), "--checkpoint", str(out / "last.pt"), "--out", str(tmp_path / "m.png"),
                     "--force", "--depth", str(f), "--json"]) == 0
    a, b = capsys.readouterr().out.strip().splitlines()
    assert a == b
    kept = png.read_bytes()
    assert main(["predict", str(image), "--checkpoint", str(out / "last.pt"), "--out", str(png), "--force",
                 "--depth", str(png)]) == 2  # the output picture never replaces the depth it read
    assert png.read_bytes() == kept and str(png) in one_line(capsys)
    assert main(["predict", str(image), "--checkpoint", str(out / "last.pt"), "--out",
                 str(tmp_path / "m.png"), "--force"]) == 2
    assert "pass --depth FILE" in one_line(capsys)


def test_rgb_checkpoint_refuses_depth(run, tmp_path, capsys):
    e = synthetic_episode(98, seed=3, size=SIZE, traj_len=2)
    image, npy = tmp_path / "in.png", tmp_path / "d.npy"
    cv2.imwrite(str(image), cv2.cvtColor(e.pre_rgb, cv2.COLOR_RGB2BGR))
    np.save(npy, depth_of(e.pre_mask, np.random.default_rng(6)))
    assert load_checkpoint(run / "last.pt")["model_config"].input == "rgb"
    capsys.readouterr()
    assert main(["predict", str(image), "--checkpoint", str(run / "last.pt"), "--out", str(tmp_path / "m.png"),
                 "--depth", str(npy)]) == 2
    assert "colour only" in one_line(capsys)


def test_padding_to_the_image_size_pads_heights_with_the_table(with_depth):
    data = open_training_data(with_depth, input="rgbd", image_size=SIZE + 16, batch=4)
    items = next(iter(data.train))
    x, cls, _ = data.batch_to(items, torch.device("cpu"))
    assert x.shape == (4, 4, SIZE + 16, SIZE + 16) and cls.shape == (4, SIZE + 16, SIZE + 16)
    top, left = data.pad
    assert (x[:, 3, :top] == 0).all() and (x[:, 3, :, :left] == 0).all()  # the table's height
    torch.testing.assert_close(x[:, :3, :top], torch.tensor(fill_values("rgb")).view(1, 3, 1, 1).expand(4, 3, top,
                                                                                                        SIZE + 16))
    torch.testing.assert_close(x[:, 3, top:top + SIZE, left:left + SIZE], items["depth"])
    inputs = data.predict_inputs(2)
    assert all(d.shape == (SIZE + 16, SIZE + 16) and s.rgb.shape[:2] == d.shape for s, d in inputs)
