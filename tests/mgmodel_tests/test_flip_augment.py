"""The flip-only ablation of the 22x augmentation (``--augment flip``): two variants, the sample as it
is and upside down with its grasp mapped, never a rotation."""

from __future__ import annotations

import numpy as np
from torch.utils.data import DataLoader

from mgdata.augment import FLIP_VARIANTS, augment
from mgdata.episode.labels import LabelConfig, label_map, wrap
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import open_dataset
from mgmodel.choices import AUGMENT_CHOICES
from mgmodel.loader import GraspDataset

from helpers import write_shard

SIZE = 64


def test_flip_variant_is_the_image_upside_down_with_the_grasp_mapped():
    sample = synthetic_episode(3, size=SIZE).sample()
    same, flipped = (augment(sample, flip, degrees) for flip, degrees in FLIP_VARIANTS)
    np.testing.assert_array_equal(same.rgb, sample.rgb)
    np.testing.assert_array_equal(flipped.rgb, sample.rgb[::-1])
    np.testing.assert_array_equal(flipped.mask, sample.mask[::-1])
    assert (flipped.u, flipped.v) == (sample.u, SIZE - 1 - sample.v)
    assert flipped.angle == wrap(-sample.angle) and flipped.label == sample.label


def test_flip_mode_draws_between_exactly_the_two_flip_variants(tmp_path):
    path = str(tmp_path / "a.zarr")
    write_shard(path, [synthetic_episode(i, size=SIZE) for i in range(12)], SIZE, 4)
    assert "flip" in AUGMENT_CHOICES
    ds = GraspDataset(path, augment="flip", seed=2)
    assert ds.variants == FLIP_VARIANTS and len(ds.variants) == 2
    source = open_dataset([path])
    seen = set()
    for epoch in range(4):
        ds.set_epoch(epoch)
        for x in DataLoader(ds, batch_size=None):
            flip, degrees = bool(x["flip"]), float(x["degrees"])
            assert degrees == 0.0
            seen.add(flip)
            s = augment(source.episode(int(x["index"])).sample(), flip, 0)
            want = label_map(s.rgb, s.mask, s.u, s.v, s.angle, s.label, LabelConfig())
            np.testing.assert_array_equal(x["image"].numpy(), want.image.transpose(2, 0, 1) / np.float32(255))
            np.testing.assert_array_equal(x["cls"].numpy(), want.cls)
    assert seen == {False, True}
