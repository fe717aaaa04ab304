import dataclasses
import math

import numpy as np
import pytest

from mgdata.errors import DataError, VersionError
from mgdata.episode.records import Episode, SceneObject, Trajectory, angle_of_index, episodes_equal, index_of_angle
from mgdata.episode.schema import validate
from mgdata.episode.synthetic import synthetic_episode


def _images(ep):
    return dict(pre_rgb=ep.pre_rgb, pre_mask=ep.pre_mask, post_rgb=ep.post_rgb, post_mask=ep.post_mask, depth=ep.depth,
                post_depth=ep.post_depth)


def test_meta_round_trip_is_exact():
    ep = synthetic_episode(5, depth=True)
    back = Episode.from_meta(ep.meta(), _images(ep))
    assert episodes_equal(ep, back)
    validate("metagrasp.grasp_episode", ep.meta())


def test_training_sample_follows_the_paper():
    for i in range(10):
        ep = synthetic_episode(i)
        s = ep.sample()
        expect = ep.post_rgb if ep.grasp.success else ep.pre_rgb
        assert s.rgb is expect and s.label == int(ep.grasp.success)


@pytest.mark.parametrize("change, field", [
    (dict(pre_rgb=np.zeros((224, 224, 3), np.float32)), "pre_rgb: dtype"),
    (dict(pre_mask=np.zeros((224, 223), bool)), "pre_mask: shape"),
    (dict(post_mask=np.zeros((224, 224), np.uint8)), "post_mask: dtype"),
    (dict(depth=np.zeros((224, 224), np.float64)), "depth"),
])
def test_bad_images_name_the_field(change, field):
    ep = synthetic_episode(0)
    with pytest.raises(DataError, match=field):
        dataclasses.replace(ep, **change)


def test_pixel_outside_image():
    ep = synthetic_episode(0)
    g = dataclasses.replace(ep.grasp, u=224)
    with pytest.raises(DataError, match="outside the 224x224 image"):
        dataclasses.replace(ep, grasp=g)


@pytest.mark.parametrize("kw, msg", [
    (dict(angle_index=16), "angle_index"), (dict(angle_index=-1), "angle_index"),
    (dict(angle=7.0), "grasp.angle"), (dict(angle=math.nan), "grasp.angle"),
    (dict(world_point=np.array([0, np.nan, 0])), "world_point"), (dict(reason="exploded"), "reason"),
])
def test_bad_grasp(kw, msg):
    g = synthetic_episode(0).grasp
    with pytest.raises(DataError, match=msg):
        dataclasses.replace(g, **kw)


def test_nan_pose_and_trajectory():
    with pytest.raises(DataError, match="pose: contains NaN"):
        SceneObject("a", "s", "h", 1.0, np.array([0, 0, 0, 1, 0, 0, np.nan]))
    with pytest.raises(DataError, match="trajectory.pose"):
        Trajectory(np.array([0, 1]), np.full((2, 7), np.inf), np.zeros(2))
    with pytest.raises(DataError, match="non-decreasing"):
        Trajectory(np.array([5, 1]), np.zeros((2, 7)), np.zeros(2))


def test_schema_refuses_newer_major_and_names_migrate_for_older_minor():
    meta = synthetic_episode(0).meta()
    with pytest.raises(VersionError, match="newer"):
        validate("metagrasp.grasp_episode", {**meta, "schema_version": "2.0"})
    with pytest.raises(VersionError, match="metagrasp migrate"):
        validate("metagrasp.grasp_episode", {**meta, "schema_version": "1.0"})
    with pytest.raises(DataError, match="expected 'metagrasp.grasp_episode'"):
        validate("metagrasp.grasp_episode", {**meta, "schema": "other"})
    bad = {**meta, "grasp": {**meta["grasp"], "angle_index": 99}}
    with pytest.raises(DataError, match="field grasp.angle_index"):
        validate("metagrasp.grasp_episode", bad)


def test_angle_bins():
    assert [index_of_angle(angle_of_index(i)) for i in range(16)] == list(range(16))
    assert index_of_angle(2 * math.pi - 0.01) == 0


def test_source_and_randomization_round_trip():
    ep = synthetic_episode(2)
    ep.objects[0].source = "procedural:mug"
    ep.randomization = {"profile": "standard", "table": None, "objects": [{"id": ep.objects[0].id, "colour": None}],
                        "light": {"direction": [0.0, 0.6, -0.8], "colour": [1.0, 1.0, 1.0], "intensity": 0.7,
                                  "ambient": 0.4},
                        "camera": {"height_offset": 0.01, "tilt_deg": 0.5, "tilt_axis_deg": 90.0},
                        "noise_sigma": 2.0, "noise_seed": 3}
    meta = ep.meta()
    validate("metagrasp.grasp_episode", meta)
    back = Episode.from_meta(meta, _images(ep))
    assert episodes_equal(ep, back) and back.objects[0].source == "procedural:mug"
    assert synthetic_episode(2).meta()["scene"]["randomization"] == {"profile": "none"}


def test_episode_hop_v1_2_to_v1_3_fills_no_randomization_and_empty_sources():
    import json

    from mgdata.migrate import HOPS, upgrade
    from mgdata.migrate.hops import episode_v1_2_to_v1_3

    meta = synthetic_episode(0, size=32).meta()
    old = json.loads(json.dumps(meta))
    del old["scene"]["randomization"]
    for o in old["scene"]["objects"]:
        del o["source"]
    old["schema_version"] = "1.2"
    with pytest.raises(VersionError, match="migrate"):
        validate("metagrasp.grasp_episode", old)
    assert HOPS[("metagrasp.grasp_episode", "1.2")].upgrade is episode_v1_2_to_v1_3
    new = upgrade(old)
    validate("metagrasp.grasp_episode", new)
    assert new["scene"]["randomization"] == {"profile": "none"}
    assert all(o["source"] == "" for o in new["scene"]["objects"])
    assert new == meta, "a synthetic episode is unrandomized and sourceless: the hop restores it exactly"
    kept = upgrade({**old, "scene": {**old["scene"], "objects": [{**o, "source": "a.obj"} for o in
                                                                   old["scene"]["objects"]]}})
    assert all(o["source"] == "a.obj" for o in kept["scene"]["objects"]), "the hop keeps what is there"


def test_episode_hop_v1_3_to_v1_4_records_the_ideal_sensor():
    """Recordings before 1.4 were made from the rendered images: the hop says so, and 1.4 requires the field."""
    import json

    from mgdata.migrate import HOPS, upgrade
    from mgdata.migrate.hops import episode_v1_3_to_v1_4
    from mgdata.episode.records import IDEAL_SENSOR

    meta = synthetic_episode(0, size=32).meta()
    assert meta["sensor"] == IDEAL_SENSOR
    old = json.loads(json.dumps(meta))
    del old["sensor"]
    with pytest.raises(DataError, match="sensor"):
        validate("metagrasp.grasp_episode", old)
    old["schema_version"] = "1.3"
    assert HOPS[("metagrasp.grasp_episode", "1.3")].upgrade is episode_v1_3_to_v1_4
    new = upgrade(old)
    validate("metagrasp.grasp_episode", new)
    assert new == meta
    partial = {**meta, "sensor": {"name": "realistic", "depth": {"baseline_m": 0.075}, "colour": None}}
    with pytest.raises(DataError, match="sensor"):
        validate("metagrasp.grasp_episode", partial)


def test_episode_hop_v1_4_to_v1_5_records_no_post_depth():
    """Before 1.5 only the pre-grasp depth was stored: the hop says the post view has none, 1.5 requires the field,
    and a migrated positive with depth refuses to hand out its pre-grasp depth as its sample's."""
    import json

    from mgdata.migrate import HOPS, upgrade
    from mgdata.migrate.hops import episode_v1_4_to_v1_5

    ep = next(e for e in (synthetic_episode(i, size=32, depth=True) for i in range(20)) if e.grasp.success)
    meta = ep.meta()
    assert meta["images"] == {"has_depth": True, "has_post_depth": True}
    old = json.loads(json.dumps(meta))
    del old["images"]["has_post_depth"]
    with pytest.raises(DataError, match="has_post_depth"):
        validate("metagrasp.grasp_episode", old)
    old["schema_version"] = "1.4"
    assert HOPS[("metagrasp.grasp_episode", "1.4")].upgrade is episode_v1_4_to_v1_5
    new = upgrade(old)
    validate("metagrasp.grasp_episode", new)
    assert new == {**meta, "images": {"has_depth": True, "has_post_depth": False}}
    images = {**_images(ep), "post_depth": None}
    migrated = Episode.from_meta(new, images)
    assert migrated.post_depth is None and migrated.depth is ep.depth
    with pytest.raises(DataError, match="without post_depth"):
        migrated.sample_depth()
    assert ep.sample_depth() is ep.post_depth
    with pytest.raises(DataError, match="has_post_depth"):
        Episode.from_meta(meta, images)  # the record promises a post depth the images lack


def test_the_sample_depth_is_the_depth_of_the_samples_view():
    for i in range(10):
        ep = synthetic_episode(i, size=32, depth=True)
        assert ep.sample_depth() is (ep.post_depth if ep.grasp.success else ep.depth)
        assert not np.array_equal(ep.post_depth, ep.depth)
    assert synthetic_episode(0, size=32).sample_depth() is None
    ep = synthetic_episode(0, size=32, depth=True)
    with pytest.raises(DataError, match="post_depth: recorded without"):
        Episode(**{**ep.__dict__, "depth": None})
    with pytest.raises(DataError, match=r"post_depth: float64"):
        Episode(**{**ep.__dict__, "post_depth": ep.depth.astype(np.float64)})
