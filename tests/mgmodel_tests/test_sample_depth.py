"""A training sample's depth is the depth of its own image's view: a CGS positive is trained on the view after
the correction (post_rgb), so its depth is the post view's, recorded beside it; a shard that recorded only the
pre-grasp depth (before episode v1.5) is refused for depth input, not paired with the wrong pose."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from helpers import write_shard
from mgdata.augment import AugmentedShard, AugmentedView, materialize
from mgdata.augment.view import read_training_depth
from mgdata.errors import DataError
from mgdata.episode.labels import LabelConfig
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrShard
from mgmodel.depth import height_image
from mgmodel.loader import GraspDataset, open_training_data
from mgmodel.loader.decode import align

SIZE = 32
N = 16


def _episodes(n: int = N, post: bool = True) -> list:
    """Synthetic episodes whose pre and post depth differ everywhere: an object 2 cm tall in the pre view
    and 6 cm tall in the post view, so each height image says which view it came from."""
    out = []
    for i in range(n):
        e = synthetic_episode(i, seed=5, size=SIZE, traj_len=2)
        pre = np.where(e.pre_mask, 0.73, 0.75).astype(np.float32)
        after = np.where(e.post_mask, 0.69, 0.75).astype(np.float32) if post else None
        out.append(dataclasses.replace(e, depth=pre, post_depth=after))
    return out


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("sample-depth") / "s.zarr")
    eps = _episodes()
    assert {e.label for e in eps} == {0, 1}
    return path, write_shard(path, eps, SIZE, block=4, has_depth=True)


@pytest.fixture(scope="module")
def old_shard(tmp_path_factory):
    """A shard with depth as recorded before episode v1.5: the pre-grasp view's only."""
    path = str(tmp_path_factory.mktemp("old-depth") / "old.zarr")
    return path, write_shard(path, _episodes(post=False), SIZE, block=4, has_depth=True, post_depth=False)


def test_a_positives_depth_is_its_post_view_and_a_negatives_its_pre_view(shard):
    path, eps = shard
    z = ZarrShard(path)
    assert "post_depth" in z.fields
    labels = z.labels()
    got = read_training_depth(z, 0, len(z), labels)
    for i, e in enumerate(eps):
        np.testing.assert_array_equal(z.episode(i).post_depth, e.post_depth)
        np.testing.assert_array_equal(got[i], e.post_depth if e.label else e.depth)
        np.testing.assert_array_equal(got[i], e.sample_depth())
    ds = GraspDataset([path], depth=True, shuffle=False, batch_size=N, image_dtype="uint8")
    batch = next(iter(ds))
    cfg = LabelConfig()
    by_id = {e.episode_id: e for e in eps}
    for b, eid in enumerate(batch["episode_id"].tolist()):
        e = by_id[eid]
        want = align(height_image(e.sample_depth()), e.grasp.u, e.grasp.v, e.grasp.angle, cfg)
        np.testing.assert_allclose(batch["depth"][b].numpy(), want, atol=1e-6)
        if e.label:  # the object stands 6 cm tall where its image shows it, not 2 cm where it stood before
            wrong = align(height_image(e.depth), e.grasp.u, e.grasp.v, e.grasp.angle, cfg)
            assert not np.allclose(batch["depth"][b].numpy(), wrong, atol=1e-3)
            assert batch["depth"][b].numpy().max() == pytest.approx(0.06, abs=1e-3)


def test_the_augmented_shard_and_the_lazy_view_carry_each_items_own_view(shard, tmp_path):
    path, eps = shard
    variants = [(False, 0), (True, 5)]
    view = AugmentedView([path], variants)
    dst = tmp_path / "aug.zarr"
    aug = materialize([path], dst, block=8, workers=1, progress=False, variants=variants)
    assert aug.attrs["depth_view"] == "sample"
    for j in range(len(view)):
        i, flip, degrees = view.item(j)
        raw = view.depth(j)
        np.testing.assert_array_equal(aug.depth(j), raw)
        if (flip, degrees) == (False, 0):
            np.testing.assert_array_equal(raw, eps[i].sample_depth())
    batch = next(iter(GraspDataset([str(dst)], depth=True, shuffle=False, batch_size=len(view))))
    positives = batch["label"].numpy() == 1
    assert batch["depth"][positives].amax(dim=(1, 2)).min() == pytest.approx(0.06, abs=1e-3)


def test_a_shard_with_pre_grasp_depth_only_is_refused_for_depth_input(old_shard, tmp_path):
    path, eps = old_shard
    z = ZarrShard(path)
    assert z.attrs["has_depth"] and "post_depth" not in z.fields and z.episode(0).post_depth is None
    for seen in ("rgbd", "depth"):
        with pytest.raises(DataError, match=rf"^{path}: the shard's depth is the pre-grasp view's only.*re-collect"):
            open_training_data([path], input=seen)
    with pytest.raises(DataError, match="pre-grasp view's only"):
        GraspDataset([path], depth=True)
    with pytest.raises(DataError, match="no post_depth"):
        read_training_depth(z, 0, len(z), z.labels())
    assert next(iter(GraspDataset([path], batch_size=4)))["image"].shape[0] == 4  # colour alone still trains
    aug = materialize([path], tmp_path / "aug.zarr", block=8, workers=1, progress=False, variants=[(False, 0)])
    assert not aug.attrs["has_depth"] and "depth" not in aug.fields  # no depth rather than the wrong one
    with pytest.raises(DataError, match="carries no depth"):
        open_training_data([str(tmp_path / "aug.zarr")], input="rgbd")


def test_an_augmented_shard_made_before_depth_followed_the_view_is_refused(shard, tmp_path):
    import zarr

    path, _ = shard
    dst = tmp_path / "aug.zarr"
    materialize([path], dst, block=8, workers=1, progress=False, variants=[(False, 0)])
    group = zarr.open_group(str(dst), mode="r+", zarr_format=3)
    attrs = dict(group.attrs)
    del attrs["depth_view"]
    group.attrs.clear()
    group.attrs.update(attrs)
    assert AugmentedShard(dst).depth(0) is not None
    with pytest.raises(DataError, match=r"pre-grasp view's only.*re-run `metagrasp augment`"):
        open_training_data([str(dst)], input="rgbd")


def test_a_writer_refuses_to_mix_episodes_with_and_without_post_depth(old_shard, tmp_path):
    path, _ = old_shard
    with pytest.raises(DataError, match="post_depth present, the shard has no post_depth"):
        write_shard(path, [dataclasses.replace(_episodes(1)[0], episode_id=100)], SIZE, block=4, has_depth=True)
    with pytest.raises(DataError, match="post_depth missing, the shard stores post_depth"):
        write_shard(str(tmp_path / "new.zarr"), _episodes(1, post=False), SIZE, block=4, has_depth=True)
