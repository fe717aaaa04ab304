"""The RGB-D sensor model against its published parameters, depth-only segmentation, and
observations that carry no simulator ground truth."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import ndimage

from mgrobot.policy.perception import segment
from mgrobot.sim.layouts import place_object
from mgrobot.sim.sensor import SENSORS, DepthNoise, Sensor, SensorModel, noisy_depth, sensor_model

SIZE = 224
F = 390.6  # the scene camera's focal length at 224 px (fovy 32°)
K = np.array([[F, 0, (SIZE - 1) / 2], [0, F, (SIZE - 1) / 2], [0, 0, 1.0]])
GREY = np.full((SIZE, SIZE, 3), 128, np.uint8)
REALISTIC = SENSORS["realistic"].depth


def _rays() -> np.ndarray:
    vs, us = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    return np.stack([(us - K[0, 2]) / F, (vs - K[1, 2]) / F, np.ones((SIZE, SIZE))], -1)


def _plane(distance: float, tilt_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth (m along the optical axis) of a plane ``distance`` m away along the axis, its normal
    tilted ``tilt_deg`` about the camera's y axis, and each pixel's angle to it (rad)."""
    a = math.radians(tilt_deg)
    n = np.array([math.sin(a), 0.0, -math.cos(a)])
    rays = _rays()
    depth = distance * n[2] / (rays @ n)
    cos = np.abs(rays @ n) / np.linalg.norm(rays, axis=-1)
    return depth.astype(np.float32), np.arccos(cos)


def _capture(depth, params: DepthNoise = REALISTIC, seed: int = 0, rgb=GREY) -> np.ndarray:
    return noisy_depth(depth, rgb, K, params, np.random.default_rng(seed))


@pytest.mark.parametrize("z", [0.6, 0.75, 1.0, 1.5])
def test_axial_error_against_range_matches_nguyen(z):
    """On a plane facing the camera the error is unbiased and its spread is Nguyen et al.'s σ_z(z)
    with Khoshelham & Elberink's disparity quantisation on top (± 5 %, 50,000 pixels)."""
    depth = np.full((SIZE, SIZE), z, np.float32)
    seen = _capture(depth)
    error = (seen[seen > 0] - z).astype(np.float64)
    assert (seen > 0).mean() == 1.0
    expected = math.hypot(float(REALISTIC.axial_sigma(z)), float(REALISTIC.depth_step(z)) / math.sqrt(12))
    assert 0.0012 + 0.0019 * (z - 0.4) ** 2 == pytest.approx(float(REALISTIC.axial_sigma(z)))
    assert error.std() == pytest.approx(expected, rel=0.05)
    assert abs(error.mean()) < 0.05 * expected


def test_axial_error_grows_with_range():
    spread = [float(np.std(_capture(np.full((SIZE, SIZE), z, np.float32)) - z)) for z in (0.5, 0.75, 1.0, 1.5, 2.0)]
    assert all(a < b for a, b in zip(spread, spread[1:]))
    assert spread[0] == pytest.approx(0.0012, rel=0.15) and spread[-1] > 4 * 0.0012


def test_axial_error_grows_with_the_surface_angle():
    """Nguyen et al.'s angle term: on a plane tilted 50° (35–66° to the rays) the spread is σ_z(z, θ)
    (lateral noise off, so that a shifted pixel on the slope does not add its own error)."""
    params = dataclasses.replace(REALISTIC, lateral_px=0.0, lateral_angle_px=0.0)
    depth, theta = _plane(0.9, 50.0)
    seen = _capture(depth, params)
    ok = seen > 0
    assert ok.mean() > 0.97
    expected = np.hypot(params.axial_sigma(depth, theta), params.depth_step(depth) / math.sqrt(12))
    ratio = ((seen - depth)[ok] / expected[ok]).astype(np.float64)
    assert ratio.std() == pytest.approx(1.0, abs=0.06)
    steep = ok & (theta > math.radians(60))
    facing = np.hypot(params.axial_sigma(depth, 0.0), params.depth_step(depth) / math.sqrt(12))
    assert ((seen - depth)[steep] / facing[steep]).std() > 1.15  # more than a surface facing the camera
    assert ((seen - depth)[steep] / expected[steep]).std() == pytest.approx(1.0, abs=0.08)


def test_grazing_surfaces_and_dark_ones_give_no_depth():
    steep, theta = _plane(0.75, 78.0)
    seen = _capture(steep)
    beyond = theta > math.radians(REALISTIC.max_angle_deg + 2)
    assert beyond.mean() > 0.5 and (seen[beyond] == 0).mean() > 0.98
    moderate, _ = _plane(0.75, 45.0)
    assert (_capture(moderate) > 0).mean() > 0.99
    dark = GREY.copy()
    dark[50:100, 50:100] = 8  # luma 8 / 255 < 0.06
    flat = _capture(np.full((SIZE, SIZE), 0.75, np.float32), rgb=dark)
    assert (flat[55:95, 55:95] == 0).all() and (flat[120:, 120:] > 0).all()


def test_projector_shadow_and_edges_lose_depth_as_the_geometry_says():
    """A 10 cm box on the table: the band the projector (7.5 cm to the camera's +x) cannot light is
    f·b·(1/z_top − 1/z_table) px wide on the −u side; the other edges lose a pixel or two."""
    depth = np.full((SIZE, SIZE), 0.75, np.float32)
    depth[80:140, 80:140] = 0.65
    seen = _capture(depth)
    width = REALISTIC.shadow_px(0.65, 0.75, F)
    assert width == pytest.approx(6.0, abs=0.1)
    rows = slice(85, 135)
    left = (seen[rows, 60:80] == 0).sum(1)  # the 20 table pixels left of the box
    right = (seen[rows, 140:160] == 0).sum(1)
    assert left.mean() == pytest.approx(width, abs=1.5)
    assert right.mean() < 1.5 and right.mean() > 0.1  # the edge loses some, the rest is seen
    assert (seen[rows, 90:130] == 0).mean() < 0.02  # the box's top is seen
    assert (seen[170:, :] == 0).mean() < 0.005  # so is the open table


def test_depth_comes_in_disparity_steps():
    params = dataclasses.replace(REALISTIC, axial_base_m=0.0, axial_quad=0.0, axial_angle=0.0)
    depth = np.linspace(0.70, 0.80, SIZE, dtype=np.float32)[None, :].repeat(SIZE, 0)
    levels = np.unique(_capture(depth, params)[:, 20:-20])
    steps = np.diff(levels)
    assert steps.min() > 0.8 * float(params.depth_step(0.70)) and steps.max() < 1.1 * float(params.depth_step(0.80))
    assert float(params.depth_step(0.75)) == pytest.approx(0.75 ** 2 / 8 / (580 * 0.075))


def test_sensor_is_seeded_and_its_parameters_serialize():
    model = sensor_model("realistic")
    depth = np.full((SIZE, SIZE), 0.75, np.float32)
    a, b = Sensor(model, 5), Sensor(model, 5)
    rgb_a, depth_a = a.capture(GREY, depth, K)
    rgb_b, depth_b = b.capture(GREY, depth, K)
    assert np.array_equal(depth_a, depth_b) and np.array_equal(rgb_a, rgb_b)
    assert not np.array_equal(a.capture(GREY, depth, K)[1], depth_a)  # the next frame has its own noise
    a.reset(5)
    assert np.array_equal(a.capture(GREY, depth, K)[1], depth_a)
    noise = rgb_a.astype(int) - 128
    assert 0.5 < noise.std() < 20 and not np.array_equal(rgb_a, GREY)
    ideal = Sensor(sensor_model("ideal"), 5)
    rgb_i, depth_i = ideal.capture(GREY, depth, K)
    assert ideal.ideal and rgb_i is GREY and np.array_equal(depth_i, depth)
    d = json.loads(json.dumps(model.to_dict()))
    assert SensorModel.from_dict(d) == model and d["depth"]["baseline_m"] == 0.075
    with pytest.raises(ValueError, match="choose one of ideal, realistic"):
        sensor_model("kinect")


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_segment_splits_touching_boxes_on_noisy_depth():
    """Two boxes pressed together (10 and 5 cm tall) and one apart, through the realistic sensor."""
    depth = np.full((SIZE, SIZE), 0.75, np.float32)
    boxes = {"tall": (slice(80, 140), slice(80, 120), 0.65), "low": (slice(80, 140), slice(120, 150), 0.70),
             "apart": (slice(150, 190), slice(30, 70), 0.72)}
    truth = {}
    for name, (rows, cols, z) in boxes.items():
        depth[rows, cols] = z
        truth[name] = np.zeros((SIZE, SIZE), bool)
        truth[name][rows, cols] = True
    seen = segment(_capture(depth, seed=3), K)
    assert len(seen.masks) == 3 and set(seen.masks) == {"segment-1", "segment-2", "segment-3"}
    for name, m in truth.items():
        assert max(_iou(s, m) for s in seen.masks.values()) > 0.88, name
    assert np.abs(seen.heights[100:120, 90:110] - 0.10).max() < 0.01
    assert seen.invalid.any() and (seen.depth > 0).all()  # the sensor's holes, filled


def test_segment_splits_same_height_boxes_by_colour_only_when_given_it():
    depth = np.full((SIZE, SIZE), 0.75, np.float32)
    depth[80:140, 80:150] = 0.68
    rgb = GREY.copy()
    rgb[80:140, 80:115] = (200, 60, 60)
    rgb[80:140, 115:150] = (60, 160, 60)
    sensor = Sensor(sensor_model("realistic"), 4)
    seen_rgb, seen_depth = sensor.capture(rgb, depth, K)
    assert len(segment(seen_depth, K).masks) == 1  # one block to depth alone
    split = segment(seen_depth, K, rgb=seen_rgb)
    left = np.zeros((SIZE, SIZE), bool)
    left[80:140, 80:115] = True
    right = np.zeros((SIZE, SIZE), bool)
    right[80:140, 115:150] = True
    assert len(split.masks) == 2
    assert all(max(_iou(s, m) for s in split.masks.values()) > 0.85 for m in (left, right))


# ---------------------------------------------------------------- real scenes (SAPIEN)


@pytest.fixture(scope="module")
def touching_scene():
    """A 10 cm tall box against a 3 cm tall beam, and a cube apart, settled on the grey workspace."""
    from mgrobot.evaluation.scenarios import ScenarioConfig, Workspace
    from mgrobot.sim.objects import make_box

    ws = Workspace(ScenarioConfig(image_size=SIZE, profile="fast"), "grey")
    rng = np.random.default_rng(0)
    tall = ws.scene.add_object(make_box((0.04, 0.05, 0.10), "tall"))
    beam = ws.scene.add_object(make_box((0.09, 0.05, 0.03), "beam"))
    cube = ws.scene.add_object(make_box((0.04, 0.04, 0.04), "cube"))
    place_object(ws.scene, tall, rng, xy=(-0.02, 0.02), yaw=0.0, settle=False)
    place_object(ws.scene, beam, rng, xy=(0.045, 0.02), yaw=0.0, settle=False)
    place_object(ws.scene, cube, rng, xy=(-0.05, -0.10), yaw=0.4)
    return ws


@pytest.mark.sim
def test_sensor_masks_of_a_real_scene_match_the_simulator(touching_scene):
    from mgrobot.policy import PolicyObservation

    scene = touching_scene.scene
    oracle = PolicyObservation.from_scene(scene)
    seen = PolicyObservation.from_scene(scene, Sensor(sensor_model("realistic"), 1))
    truth = oracle.masks
    assert set(truth) == {"tall", "beam", "cube"}
    touching = truth["tall"] & np.roll(truth["beam"], -1, axis=1) | truth["tall"] & np.roll(truth["beam"], 1, axis=1)
    assert touching.sum() > 5  # the two are in contact in the image
    assert len(seen.masks) == 3
    for name, m in truth.items():
        best = max(_iou(s, m) for s in seen.masks.values())
        assert best > 0.8, (name, best)
    heights = seen.height_map()
    top = ndimage.binary_erosion(truth["tall"], iterations=3)
    assert top.sum() > 50
    assert np.median(heights[top]) == pytest.approx(0.10, abs=0.006)
    assert not np.array_equal(seen.rgb, oracle.rgb) and not np.array_equal(seen.depth, oracle.depth)
    # raw_depth keeps the sensor's holes (zeros) that perception filled in depth; ideal: the rendered depth
    holes = seen.raw_depth == 0
    assert 0 < holes.mean() < 0.5 and (seen.depth[holes] > 0).all()
    assert np.array_equal(seen.raw_depth[~holes], seen.depth[~holes])
    assert oracle.raw_depth is not None and np.array_equal(oracle.raw_depth, oracle.depth)


@pytest.mark.sim
def test_a_realistic_observation_carries_no_simulator_ground_truth(touching_scene):
    """Nothing in the observation names an object or leads back to the scene: masks are keyed by
    segment, the point lookup is the camera's, and only the ideal sensor gives the oracle's masks."""
    from mgrobot.policy import PolicyObservation
    from mgrobot.sim.camera import world_to_pixel

    scene = touching_scene.scene
    obs = PolicyObservation.from_scene(scene, Sensor(sensor_model("realistic"), 2))
    ids = {o.model.id for o in scene.objects}
    assert obs.masks and all(k.startswith("segment-") for k in obs.masks) and not ids & set(obs.masks)
    seg = scene.observe().seg
    for m in obs.masks.values():
        assert not any(np.array_equal(m, seg == o.seg_id) for o in scene.objects)
    reachable = [getattr(obs.pixel_to_world, "__self__", None), *getattr(obs.pixel_to_world, "args", ()),
                 *vars(obs).values()]
    assert not any(x is scene for x in reachable)
    u, v = 40, 180  # a table pixel: the camera record alone puts it on the table and back
    on_table = obs.pixel_to_world(u, v)
    assert abs(on_table[2]) < 1e-9 and np.allclose(world_to_pixel(obs.camera, on_table), (u, v), atol=1e-6)
    ideal = PolicyObservation.from_scene(scene, Sensor(sensor_model("ideal")))
    assert set(ideal.masks) == ids


@pytest.mark.sim
def test_an_evaluation_through_the_sensor_counts_attempts_by_the_real_object(touching_scene):
    """Under the realistic sensor the antipodal baseline plans on segments, the oracle on the simulator's
    masks, and each attempt still counts under the object the simulator says it aimed at."""
    from mgrobot.evaluation.evaluate import evaluate
    from mgrobot.policy import AntipodalOraclePolicy, AntipodalPolicy
    from mgrobot.evaluation.scenarios import ScenarioConfig
    from mgrobot.sim.objects import object_set

    models = object_set("blocks")[:2]
    config = ScenarioConfig(grasps=2, image_size=96, profile="fast", seed=3, sensor="realistic")
    for policy in (AntipodalPolicy(0), AntipodalOraclePolicy(0)):
        result = evaluate(policy, "singular", models, config=config)
        assert [a.object_id for a in result.attempts] == [m.id for m in models for _ in range(2)]
        assert all(not a.extras.get("fallback") for a in result.attempts), policy.name
        assert result.oracle == policy.oracle and result.sensor == ("ideal" if policy.oracle else "realistic")
    with pytest.raises(Exception, match="sensor"):
        ScenarioConfig(sensor="kinect")


def test_evaluate_refuses_an_unknown_sensor():
    from helpers import cli

    proc = cli("evaluate", "--policy", "antipodal", "--sensor", "kinect")
    assert proc.returncode == 2 and "--sensor" in proc.stderr and "realistic" in proc.stderr
