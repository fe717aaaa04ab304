"""Training on windows around the grasp (``metagrasp train --crop``): the windows and the runs."""

import pytest
import torch

from metagrasp.cli import main
from mgdata.episode.labels import BACKGROUND, GRASPABLE, UNGRASPABLE, LabelConfig
from mgmodel.loader import crop_batch, open_training_data

from runs import one_line, records, train_run

pytestmark = pytest.mark.usefixtures("one_thread")


def _losses(run):
    return [r["loss"] for r in records(run)]


def test_each_window_holds_its_grasp_away_from_the_edges_where_the_image_allows():
    torch.manual_seed(0)
    b, h, w, size = 64, 96, 80, 48
    x = torch.rand(b, 3, h, w)
    cls = torch.randint(0, 3, (b, h, w))
    weight = torch.rand(b, h, w)
    centre = torch.stack([torch.randint(0, w, (b,)), torch.randint(0, h, (b,))], 1)
    centre[0], centre[1] = torch.tensor([0, 0]), torch.tensor([w - 1, h - 1])  # corners: the window stops at the edge
    cx, ccls, cw = crop_batch(x, cls, weight, centre, size)
    assert cx.shape == (b, 3, size, size) and ccls.shape == cw.shape == (b, size, size)
    offsets = set()
    for i in range(b):
        u, v = map(int, centre[i])
        hits = [(dy, dx) for dy in range(h - size + 1) for dx in range(w - size + 1)
                if torch.equal(x[i, :, dy:dy + size, dx:dx + size], cx[i])]
        assert len(hits) == 1
        dy, dx = hits[0]
        assert torch.equal(cls[i, dy:dy + size, dx:dx + size], ccls[i])
        assert torch.equal(weight[i, dy:dy + size, dx:dx + size], cw[i])
        ru, rv = u - dx, v - dy
        assert 0 <= ru < size and 0 <= rv < size  # the grasp is in its window
        for r, p, n in ((ru, u, w), (rv, v, h)):  # ≥ size/4 from the edges unless the image ends first
            assert r >= size // 4 or p - r == 0
            assert r <= size - 1 - size // 4 or p - r == n - size
        offsets.add((ru, rv))
    assert len(offsets) > b // 2  # the place in the window is drawn, not fixed
    same = crop_batch(x, cls, weight, centre, max(h, w))
    assert all(a is b_ for a, b_ in zip(same, (x, cls, weight)))


def test_a_window_keeps_the_whole_segment_and_its_background_stands_for_the_images(shards):
    data = open_training_data(shards, batch=4)
    items = next(iter(torch.utils.data.DataLoader(data.train, batch_size=None)))
    x, cls, weight = data.batch_to(items, "cpu")
    cx, ccls, cw = data.crop_to(items, x, cls, weight, 32)
    segment = (cls == GRASPABLE) | (cls == UNGRASPABLE)
    in_window = (ccls == GRASPABLE) | (ccls == UNGRASPABLE)
    assert torch.equal(segment.sum((1, 2)), in_window.sum((1, 2))) and in_window.any()
    assert torch.equal(cw[in_window], weight[segment])
    bg = ccls == BACKGROUND
    assert torch.allclose(cw[bg], torch.tensor(LabelConfig().w_bg * (64 * 64) / (32 * 32)))


def test_a_cropped_run_trains_on_windows_resumes_exactly_and_keeps_its_crop(shards, tmp_path, capsys):
    whole, straight, split = tmp_path / "whole", tmp_path / "straight", tmp_path / "split"
    assert train_run(shards, whole, "--steps", "6", "--crop", "0") == 0
    assert train_run(shards, straight, "--steps", "6", "--crop", "32") == 0
    assert train_run(shards, split, "--steps", "3", "--crop", "32") == 0
    assert main(["train", "--out", str(split), "--steps", "6", "--resume", "--no-progress"]) == 0
    assert _losses(straight) == _losses(split)
    assert _losses(straight) != _losses(whole)
    assert torch.load(split / "last.pt", weights_only=True)["train_config"]["crop"] == 32
    capsys.readouterr()
    assert main(["train", "--out", str(split), "--steps", "8", "--resume", "--crop", "48", "--no-progress"]) == 2
    assert "--crop 48 differs from the checkpoint's 32" in one_line(capsys)
    assert train_run(shards, tmp_path / "bad", "--steps", "1", "--crop", "8") == 2
    assert "--crop: 8 is outside 32..2048 (or 0: off)" in one_line(capsys)
