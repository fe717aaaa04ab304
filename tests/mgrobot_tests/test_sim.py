"""The SAPIEN simulation core: scene, physical grasps, corrective effect, episodes, determinism.

Real SAPIEN on lavapipe; the whole file stays well under a minute on two cores (most of it is the
one-off shader compile of the first render).
"""

import math
import shutil
import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

pytestmark = pytest.mark.sim

from mgdata.errors import DataError  # noqa: E402
from mgdata.episode.records import IMAGE_FIELDS, Episode, episodes_equal, index_of_angle  # noqa: E402
from mgrobot.sim import camera as view, layouts  # noqa: E402
from mgrobot.sim.gripper import Gripper  # noqa: E402
from mgrobot.sim.objects import load_mesh_folder, make_box, object_set  # noqa: E402
from mgrobot.sim.scene import GraspScene  # noqa: E402
from mgrobot.sim.trial import run_trial  # noqa: E402

from helpers import KIT  # noqa: E402


@pytest.fixture(scope="module")
def sim():
    scene = GraspScene()
    return scene, Gripper(scene)


def centre_pixel(mask):
    vs, us = np.nonzero(mask)
    return int(round(us.mean())), int(round(vs.mean()))


def yaw_of(obj):
    return Rotation.from_quat(np.roll(obj.pose7[3:], -1)).as_euler("zyx")[0]


def test_render_sees_the_object_where_it_is(sim):
    scene, _ = sim
    obj = scene.set_object(object_set("train")[0])
    layouts.place_object(scene, obj, np.random.default_rng(0), xy=(0.08, -0.05))
    rgb, mask, depth = scene.render(obj)
    assert rgb.dtype == np.uint8 and rgb.shape == (224, 224, 3)
    assert mask.dtype == bool and mask.sum() > 200
    assert depth.dtype == np.float32 and depth[0, 0] == pytest.approx(0.75, abs=0.002)
    assert depth[mask].min() < 0.74  # the object is closer than the table
    u, v = centre_pixel(mask)
    assert u > 112 and v > 112  # +x is image right, −y is image down
    seen = view.pixel_to_world(scene.camera_record(), u, v, depth[v, u])
    assert np.allclose(seen[:2], [0.08, -0.05], atol=0.015)
    on_table = view.pixel_to_world(scene.camera_record(), 10, 200)
    assert on_table[2] == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(view.world_to_pixel(scene.camera_record(), on_table), (10, 200), atol=1e-6)
    assert scene.render(obj)[0] is rgb  # nothing moved: the cached render is reused
    assert np.allclose(scene.world_T_camera[:3, 2], [0, 0, -1])  # OpenCV z looks down


def test_centred_grasp_lifts_a_narrow_box(sim):
    scene, gripper = sim
    box = scene.set_object(make_box((0.04, 0.10, 0.05)))
    layouts.place_object(scene, box, np.random.default_rng(1), xy=(0.0, 0.05), yaw=0.0)
    u, v = centre_pixel(scene.render(box)[1])
    out = gripper.execute_grasp(u, v, 0.0, track=box)  # close along image u = world x, across the 4 cm side
    assert out.success and out.reason == "ok" and out.lifted == box.model.id
    assert out.width == pytest.approx(0.04, abs=0.003)
    tcp_z = out.trajectory.pose[:, 2]
    assert tcp_z.max() - out.world_point[2] > 0.14  # a real 15 cm lift
    assert len(out.trajectory.t_ns) > 20 and np.all(np.diff(out.trajectory.t_ns) >= 0)
    obj_z = out.trajectory.object_pose[:, 2]
    assert len(obj_z) == len(tcp_z) and obj_z.max() - obj_z[0] > 0.14  # the box itself went up with the fingers
    assert box.pose7[2] == pytest.approx(0.025, abs=0.003)  # put back down on the table
    gripper_ids = [link.entity.per_scene_id for link in gripper.art.links]
    assert not np.isin(scene.observe().seg, gripper_ids).any()  # retracted out of view


def test_box_wider_than_the_opening_fails(sim):
    scene, gripper = sim
    box = scene.set_object(make_box((0.10, 0.10, 0.04)))
    layouts.place_object(scene, box, np.random.default_rng(2), xy=(-0.05, 0.0), yaw=0.3)
    u, v = centre_pixel(scene.render(box)[1])
    out = gripper.execute_grasp(u, v, math.pi / 4)
    assert not out.success and out.reason in ("too_wide", "blocked")
    assert out.width == pytest.approx(gripper.config.max_opening, abs=0.002)


def test_closing_turns_a_slanted_box_toward_the_closing_direction(sim):
    scene, gripper = sim
    box = scene.set_object(make_box((0.03, 0.09, 0.04)))
    layouts.place_object(scene, box, np.random.default_rng(3), xy=(0.0, 0.05), yaw=0.0)
    u, v = centre_pixel(scene.render(box)[1])
    angle = math.radians(30)  # the box's short axis is 30° off the closing direction
    out = gripper.execute_grasp(u, v, angle)
    assert out.success
    misalignment = ((yaw_of(box) + angle) + math.pi / 2) % math.pi - math.pi / 2
    assert abs(misalignment) < math.radians(15)


@pytest.mark.parametrize("collector", ["cgs", "random"])
def test_trials_make_valid_episodes(sim, collector):
    scene, gripper = sim
    obj = scene.set_object(make_box((0.035, 0.06, 0.04)))
    rng = np.random.default_rng(4)
    layouts.place_object(scene, obj, rng)
    episodes = [run_trial(scene, gripper, obj, rng, collector, episode_id=i, shard="t", seed=4) for i in range(4)]
    assert any(e.grasp.success for e in episodes)
    for e in episodes:
        assert e.collector == collector and e.objects[0].id == obj.model.id
        assert e.pre_mask[e.grasp.v, e.grasp.u]  # p is an object pixel of I
        again = Episode.from_meta(e.meta(), {k: getattr(e, k) for k in IMAGE_FIELDS})
        assert episodes_equal(e, again)
        if collector == "random" or not e.grasp.success:
            assert e.post_rgb is e.pre_rgb or e.grasp.reason == "unconfirmed"
        else:
            assert not np.array_equal(e.post_mask, e.pre_mask)  # C′: the corrected pose


def test_continuous_angles_keep_the_nearest_bin(sim):
    scene, gripper = sim
    obj = scene.set_object(make_box((0.035, 0.06, 0.04)))
    rng = np.random.default_rng(6)
    e = run_trial(scene, gripper, obj, rng, continuous_angle=True)
    assert 0 <= e.grasp.angle < 2 * math.pi and e.grasp.angle_index == index_of_angle(e.grasp.angle)
    assert abs(e.grasp.angle / (math.pi / 8) - round(e.grasp.angle / (math.pi / 8))) > 1e-6


def test_same_seed_same_episodes():
    def collect():
        scene = GraspScene()
        gripper = Gripper(scene)
        rng = np.random.default_rng(7)
        obj = scene.set_object(object_set("train")[3])
        layouts.place_object(scene, obj, rng)
        return [run_trial(scene, gripper, obj, rng, episode_id=i, seed=7, stamp_ns=0) for i in range(3)]

    first, second = collect(), collect()
    assert all(episodes_equal(a, b) for a, b in zip(first, second, strict=True))
    assert [e.grasp.reason for e in first] == [e.grasp.reason for e in second]


@pytest.mark.skipif(not KIT.is_dir(), reason="KIT meshes not available here")
def test_mesh_folder_loads_kit_scans_and_rejects_a_broken_file(sim, tmp_path):
    scene, gripper = sim
    for name in ("Amicelli_800_tex.obj", "CoffeeFilters_800_tex.obj", "Clown_800_tex.obj"):
        shutil.copy(KIT / name, tmp_path / name)
    (tmp_path / "broken.stl").write_bytes(b"solid nothing\nendsolid\n")
    with pytest.raises(DataError, match="broken.stl"):
        load_mesh_folder(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        models = load_mesh_folder(tmp_path, skip_bad=True)
    assert [m.id for m in models] == ["Amicelli_800_tex", "Clown_800_tex", "CoffeeFilters_800_tex"]
    rng = np.random.default_rng(5)
    for m in models:
        assert 0.03 < m.extents.max() < 0.25
        obj = scene.set_object(m)
        layouts.place_object(scene, obj, rng)
        assert layouts.on_table(scene, obj) and scene.render(obj)[1].sum() > 100
        episode = run_trial(scene, gripper, obj, rng)
        assert episode.objects[0].mesh_hash == m.mesh_hash


def test_the_lost_object_threshold_is_the_same_table_area_at_every_image_size():
    from types import SimpleNamespace

    from mgrobot.sim.layouts import MIN_VISIBLE, min_visible

    at = lambda size: min_visible(SimpleNamespace(config=SimpleNamespace(image_size=size)))  # noqa: E731
    assert at(224) == MIN_VISIBLE and at(448) == 4 * MIN_VISIBLE
    assert at(96) == 4 and at(64) == 4  # a 17-pixel prism at 64² is in view


def test_an_inside_out_mesh_file_renders_its_top(sim, tmp_path):
    """A closed scan wound inside out (about half of the KIT set) must not render see-through:
    the back-face-culling renderer would show its floor, and its depth would read the table."""
    scene, _ = sim
    box = trimesh.creation.box([0.04, 0.06, 0.03])
    box.invert()
    assert box.volume < 0
    box.export(tmp_path / "inside_out.obj")
    model = load_mesh_folder(tmp_path)[0]
    assert trimesh.Trimesh(model.vertices, model.faces).volume > 0
    obj = scene.set_object(model)
    layouts.place_object(scene, obj, np.random.default_rng(0), xy=(0.0, 0.0))
    _, mask, depth = scene.render(obj)
    u, v = centre_pixel(mask)
    assert view.height_map(scene.camera_record(), depth)[v, u] == pytest.approx(0.03, abs=0.004)
