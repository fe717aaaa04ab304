"""collect --sensor: the recorded colour and depth are the sensor's, the labels and masks the simulator's.

One real SAPIEN workspace runs the same trials under both sensors (a trial depends on its seed,
id and attempt alone), so the two episodes may differ in what the camera gave only. The shard
and log of a realistic collection are checked by tests/mgrobot_tests/test_collect.py (the default).
"""

from __future__ import annotations

import numpy as np
import pytest

from mgdata.episode.records import IDEAL_SENSOR
from mgrobot.collect import CollectConfig
from mgrobot.collect.worker import Collector
from mgrobot.sim.sensor import Sensor, sensor_model

pytestmark = pytest.mark.sim


def test_realistic_collection_records_the_sensors_images_and_the_simulators_labels():
    collector = Collector(CollectConfig(image_size=64, profile="fast", seed=4))
    real = [collector.trial(i) for i in range(3)]
    again = collector.trial(0)
    collector.sensor = Sensor(sensor_model("ideal"))
    ideal = [collector.trial(i) for i in range(3)]
    assert np.array_equal(again.pre_rgb, real[0].pre_rgb) and np.array_equal(again.depth, real[0].depth), \
        "the sensor's noise is seeded by the trial"
    model = sensor_model("realistic").to_dict()
    for r, i in zip(real, ideal, strict=True):
        assert r.sensor == model and i.sensor == IDEAL_SENSOR and i.depth is None
        # the teacher is the same: the same trial, grasp, outcome and masks
        assert (r.grasp.u, r.grasp.v, r.grasp.angle_index, r.grasp.success) == \
            (i.grasp.u, i.grasp.v, i.grasp.angle_index, i.grasp.success)
        assert np.array_equal(r.pre_mask, i.pre_mask) and np.array_equal(r.post_mask, i.post_mask)
        assert not np.array_equal(r.pre_rgb, i.pre_rgb)
        gain = r.pre_rgb.mean() / i.pre_rgb.mean()  # the frame's exposure
        assert 0.7 < gain < 1.4 and np.abs(r.pre_rgb / gain - i.pre_rgb).mean() < 6  # noise, not another scene
        assert (r.post_rgb is r.pre_rgb) == (i.post_rgb is i.pre_rgb)  # no corrected view: the pre one, noise too
        holes = r.depth == 0
        assert 0 < holes.mean() < 0.3, "the sensor loses depth at edges and in the projector's shadow"
        z = r.depth[~holes]
        assert 0.6 < z.min() and z.max() < 0.9  # metres along the optical axis, the camera ~0.75 m up
