"""Realistic collection records each view's depth, and an on-policy trial whose view shows the policy nothing
draws a new scene.

Real SAPIEN at 64² with the fast profile. A CGS positive is trained on the view after the correction, so its
recorded post_depth must be that view's (the object where post_rgb shows it), written through the shard and
the log and read back as the sample's depth. A 3 mm plate is in the simulator's view but under the realistic
sensor's segmentation threshold (7 mm above the table), so the antipodal policy, planning on the sensor's
masks, finds nothing to grasp on it.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from helpers import write_log, write_shard
from mgdata.augment.view import read_training_depth
from mgdata.errors import DataError
from mgdata.mcap import read_mcap
from mgdata.zarr import ZarrShard
from mgrobot.collect import CollectConfig
from mgrobot.collect.worker import MAX_UNPLANNED, Collector, WorkerStats

pytestmark = pytest.mark.sim

SIZE = 64


def _meshes(folder, *names):
    folder.mkdir()
    sizes = {"plate": (0.06, 0.05, 0.003), "brick": (0.04, 0.05, 0.03)}
    for name in names:
        trimesh.creation.box(sizes[name]).export(folder / f"{name}.obj")
    return str(folder)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _raised(rendered_depth: np.ndarray) -> np.ndarray:
    """Pixels of a rendered (exact) depth image more than 3 mm nearer than the table (its median)."""
    return rendered_depth < np.median(rendered_depth) - 0.003


class Captures:
    """Every frame the collector's sensor makes: (rendered rgb, rendered depth) → (its rgb, its depth)."""

    def __init__(self, sensor):
        self.sensor, self.frames, self._real = sensor, [], sensor.capture
        sensor.capture = self

    def __call__(self, rgb, depth, K):
        out = self._real(rgb, depth, K)
        self.frames.append(((rgb, depth), out))
        return out

    def close(self):
        del self.sensor.capture


@pytest.fixture(scope="module")
def brick_collector(tmp_path_factory):
    return Collector(CollectConfig(objects=_meshes(tmp_path_factory.mktemp("m") / "meshes", "brick", "plate"),
                                   units="m", image_size=SIZE, seed=1, profile="fast", policy="antipodal"))


def test_a_positive_records_the_depth_of_its_post_view(brick_collector, tmp_path):
    captures = Captures(brick_collector.sensor)
    try:
        stats, episodes = WorkerStats(), []
        for i in range(3):
            episodes.append(brick_collector.episode(i, stats))
            if episodes[-1].label:  # its last two frames: the pre-grasp view, then the corrected one
                ((_, pre), pre_out), ((_, post), post_out) = captures.frames[-2:]
                e = episodes[-1]
                assert pre_out[1] is e.depth and post_out[1] is e.post_depth and post_out[0] is e.post_rgb
                assert _iou(_raised(pre), e.pre_mask) > 0.9
                assert _iou(_raised(post), e.post_mask) > 0.9 > _iou(_raised(post), e.pre_mask), \
                    "the post depth is the sensor's frame of the view that shows the object where post_rgb does"
    finally:
        captures.close()
    assert any(e.label for e in episodes), "the antipodal policy lifts the brick"
    for e in episodes:
        assert e.post_depth is not None and e.post_depth.dtype == np.float32
        if e.label:
            assert not np.array_equal(e.post_depth, e.depth)
        else:
            assert e.post_depth is e.depth  # no corrected view: the sample's view is the pre-grasp one
    path = str(tmp_path / "s.zarr")
    write_shard(path, episodes, SIZE, block=4, has_depth=True)
    shard = ZarrShard(path)
    got = read_training_depth(shard, 0, len(shard), shard.labels())
    for i, e in enumerate(episodes):
        np.testing.assert_array_equal(got[i], e.post_depth if e.label else e.depth)
    back = list(read_mcap(write_log(tmp_path / "log.mcap", episodes)))
    for e, b in zip(episodes, back, strict=True):
        assert b.post_depth.tobytes() == e.post_depth.tobytes() and b.depth.tobytes() == e.depth.tobytes()


def test_a_trial_on_which_the_policy_sees_nothing_draws_a_new_scene_with_one_capture(brick_collector):
    captures = Captures(brick_collector.sensor)
    try:
        stats = WorkerStats()
        per_trial = []
        for i in range(10, 16):
            before, skipped, dropped = len(captures.frames), stats.unplanned, stats.dropped_unconfirmed
            e = brick_collector.episode(i, stats)
            assert e.objects[0].id == "brick"
            per_trial.append(len(captures.frames) - before - (stats.unplanned - skipped)
                             - 2 * (stats.dropped_unconfirmed - dropped) - (1 + e.label))
    finally:
        captures.close()
    assert stats.unplanned >= 1, "seed 1 draws the plate for some of these ids"
    # a skipped trial captured its frame once (the choice's); a kept one once more only for its post view
    assert per_trial == [0] * 6


def test_a_policy_that_never_sees_anything_ends_with_one_clear_error(tmp_path):
    collector = Collector(CollectConfig(objects=_meshes(tmp_path / "meshes", "plate"), units="m", image_size=SIZE,
                                        seed=1, profile="fast", policy="antipodal"))
    stats = WorkerStats()
    with pytest.raises(DataError, match=rf"^episode 0: {MAX_UNPLANNED} trials, each in a new scene, planned no "
                                        r"grasp; the last: the antipodal policy planned no grasp.*segmentation"):
        collector.episode(0, stats)
    assert stats.unplanned == MAX_UNPLANNED and stats.trials == 0
