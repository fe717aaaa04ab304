"""Random resting poses: objects dropped from a random 3-D orientation settle on the table, seeded;
the fallback to broadest side down; --rest broadest keeps today's poses; the flag and the config.

Real SAPIEN at 96² (most of the file's time is the one-off shader compile of the first render).
"""

import math
import sys

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytestmark = pytest.mark.sim

from metagrasp.cli import main  # noqa: E402
from mgrobot.collect import CollectConfig, Collector  # noqa: E402
from mgrobot.errors import FieldError  # noqa: E402
from mgrobot.policy import PolicyObservation, RandomPolicy  # noqa: E402
from mgrobot.evaluation.scenarios import ScenarioConfig, ScenarioRun  # noqa: E402
from mgrobot.sim.gripper import build_workspace  # noqa: E402
from mgrobot.sim.layouts import MIN_VISIBLE, place_apart, place_object  # noqa: E402
from mgrobot.sim.objects import make_box, object_set  # noqa: E402
from mgrobot.sim.scene import GraspScene, SceneConfig  # noqa: E402

SIZE = 96
BOX = make_box((0.08, 0.05, 0.02), "slab")  # three different faces to lie on


@pytest.fixture(scope="module")
def scenes():
    return {rest: GraspScene(SceneConfig(SIZE, rest=rest)) for rest in ("random", "broadest")}


def rotation(obj) -> Rotation:
    return Rotation.from_quat(np.roll(obj.pose7[3:], -1))


def up_axis(obj) -> np.ndarray:
    """The world's up direction in the object's own frame."""
    return rotation(obj).inv().apply([0.0, 0.0, 1.0])


def world_vertices(obj) -> np.ndarray:
    return rotation(obj).apply(obj.model.vertices) + obj.pose7[:3]


def test_random_rest_varies_by_seed_repeats_for_a_seed_and_lies_still_in_view(scenes):
    scene = scenes["random"]
    obj = scene.set_object(BOX)
    faces, poses = set(), {}
    drops = scene.stats.drops
    for seed in range(8):
        place_object(scene, obj, np.random.default_rng([seed, 1]))
        poses[seed] = obj.pose7
        up = up_axis(obj)
        assert np.abs(up).max() > 0.99, "a box at rest lies flat on one of its faces"
        faces.add(int(np.argmax(np.abs(up))))
        pts = world_vertices(obj)
        assert abs(pts[:, 2].min()) < 0.002, "on the table"
        assert np.abs(pts[:, :2]).max() <= scene.config.workspace / 2
        assert np.linalg.norm(obj.body.linear_velocity) < 2 * scene.config.settle_speed
        assert scene.observe().mask(obj).sum() >= MIN_VISIBLE
    assert scene.stats.drops - drops == 8
    assert len(faces) >= 2, f"8 drops all came to rest on face {faces}: not a random resting pose"
    place_object(scene, obj, np.random.default_rng([3, 1]))  # the scene has seen other drops since
    assert np.allclose(obj.pose7, poses[3], atol=1e-6), "the same seed gives the same resting pose"


def test_a_drop_that_does_not_settle_or_leaves_the_workspace_falls_back_to_broadest_side_down(scenes):
    scene = scenes["random"]
    obj = scene.set_object(BOX)
    rest = Rotation.from_quat(np.roll(BOX.rest_quat, -1))
    for kwargs in ({"drop_s": 3 / 240}, {"xy": (0.19, 0.0)}):  # too short to come to rest; over the edge
        drops, fallbacks = scene.stats.drops, scene.stats.rest_fallbacks
        place_object(scene, obj, np.random.default_rng(4), **kwargs)
        assert (scene.stats.drops - drops, scene.stats.rest_fallbacks - fallbacks) == (1, 1), kwargs
        turn = rotation(obj) * rest.inv()  # a yaw alone: the broadest side is down again
        assert np.allclose(turn.apply([0.0, 0.0, 1.0]), [0.0, 0.0, 1.0], atol=1e-3), kwargs
    drops, fallbacks = scene.stats.drops, scene.stats.rest_fallbacks
    place_object(scene, obj, np.random.default_rng(4))
    assert (scene.stats.drops - drops, scene.stats.rest_fallbacks - fallbacks) == (1, 0)


#: Poses after place_object(rng [7, k]) of the first three blocks, measured with the code before random rests.
TODAY = [[0.126145, 0.08755, 0.015, 0.923765, 1e-06, -1e-06, 0.382961],
         [-0.122348, -0.098019, 0.02, 0.66098, 0.0, -1e-06, 0.750404],
         [-0.016565, 0.131001, 0.025, 0.766433, -0.0, -0.0, -0.642324]]


def test_broadest_reproduces_todays_poses(scenes):
    scene = scenes["broadest"]
    for k, model in enumerate(object_set("blocks")[:3]):
        obj = scene.set_object(model)
        place_object(scene, obj, np.random.default_rng([7, k]))
        assert np.allclose(obj.pose7, TODAY[k], atol=2e-6), model.id
    assert scene.stats.drops == scene.stats.rest_fallbacks == 0
    obj = scene.set_object(BOX)  # the drop itself, bit for bit: a yaw, then an xy, from the trial's rng
    place_object(scene, obj, np.random.default_rng(9), settle=False)
    rng = np.random.default_rng(9)
    yaw = rng.uniform(-math.pi, math.pi)
    turned = Rotation.from_euler("z", yaw) * Rotation.from_quat(np.roll(BOX.rest_quat, -1))
    pts = turned.apply(BOX.vertices)
    room = scene.config.workspace / 2 - scene.config.place_margin - (pts.max(0) - pts.min(0))[:2] / 2
    xy = rng.uniform(-room, room)
    centre = (pts.max(0) + pts.min(0)) / 2
    assert np.allclose(obj.pose7[:3], [xy[0] - centre[0], xy[1] - centre[1], 0.001 - pts[:, 2].min()], atol=1e-12)
    assert np.allclose((rotation(obj) * turned.inv()).magnitude(), 0.0, atol=1e-6)


def test_place_apart_with_random_rests_keeps_the_settled_objects_apart():
    scene, _ = build_workspace(SIZE, "fast", rest="random")
    blocks = object_set("blocks")[:6]
    place_apart(scene, blocks, np.random.default_rng(5))
    assert scene.stats.drops >= 6  # each dropped alone first, its resting orientation kept
    obs = PolicyObservation.from_scene(scene)
    assert len(obs.masks) == 6 and all(m.sum() > 5 for m in obs.masks.values())
    grow = np.ones((5, 5), np.uint8)  # 2 px ≈ 1 cm at 96²
    masks = [cv2.dilate(m.astype(np.uint8), grow) for m in obs.masks.values()]
    assert all(not (a & b).any() for i, a in enumerate(masks) for b in masks[i + 1:])
    assert all(abs(world_vertices(o)[:, 2].min()) < 0.002 for o in scene.in_play())
    lying = [o for o in scene.in_play() if o.model.id in ("blocks-03-beam", "blocks-04-plank")]
    assert any(abs(up_axis(o)[2]) < 0.9 for o in lying), "beam and plank both broadest side down"


def test_collection_drops_objects_at_random_and_stays_deterministic():
    collector = Collector(CollectConfig(samples=10, image_size=SIZE, seed=5))
    assert collector.scene.config.rest == "random"
    first = [collector.trial(i) for i in range(4)]
    again = collector.trial(2)  # after other trials in the same scene, as after a resume
    assert np.array_equal(again.pre_rgb, first[2].pre_rgb)
    assert np.allclose(again.objects[0].pose, first[2].objects[0].pose, atol=1e-6)
    totals = collector.sim_totals()
    assert totals["drops"] >= 5 and 0 <= totals["rest_fallbacks"] <= totals["drops"]


def test_evaluation_passes_the_rest_through():
    models = object_set("blocks")[:1]
    for rest in ("random", "broadest"):
        cfg = ScenarioConfig(grasps=1, image_size=SIZE, profile="fast", rest=rest)
        run = ScenarioRun(RandomPolicy(0), "singular", models, "blocks", cfg).run()
        assert len(run.attempts) == 1
        assert (run.drops >= 1) if rest == "random" else (run.drops == 0), rest
    assert ScenarioConfig().rest == "random"


def test_config_and_flags():
    assert CollectConfig().rest == "random"
    with pytest.raises(FieldError, match="rest"):
        CollectConfig(rest="sideways")
    with pytest.raises(FieldError, match="rest"):
        ScenarioConfig(rest="sideways")
    old = {k: v for k, v in CollectConfig().settings().items() if k not in ("rest", "collision")}
    assert CollectConfig.from_dict(old).rest == "broadest", "a manifest from before --rest was collected so"


@pytest.mark.parametrize("verb", [["collect", "--out", "never"], ["evaluate", "--policy", "random"]])
def test_a_bad_rest_is_a_one_line_error_naming_the_flag(tmp_path, capsys, verb, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        sys.exit(main([*verb, "--rest", "sideways"]))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--rest" in err
    assert not (tmp_path / "never").exists()
    with pytest.raises(SystemExit):
        main([verb[0], "--help"])
    assert "--rest {random,broadest}" in capsys.readouterr().out
