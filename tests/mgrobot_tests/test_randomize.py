"""Domain randomization: profiles and their one-line errors, textures apart from the evaluation's, knobs recorded
and schema-valid, determinism, the plain scene unchanged by ``none``, and a tilted camera whose record is true.

The scene tests run real SAPIEN at small images; the file stays around half a minute on two cores.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest

from metagrasp.cli import main
from mgdata.errors import DataError
from mgdata.episode.records import EPISODE_SCHEMA, Episode, episodes_equal
from mgdata.episode.schema import validate
from mgrobot.collect import CollectConfig
from mgrobot.errors import FieldError
from mgrobot.evaluation import UNSEEN_TEXTURES, ScenarioConfig
from mgrobot.sim.constants import TEXTURES
from mgrobot.sim.layouts import place_object
from mgrobot.sim.randomize import NONE, PRESETS, TABLE_FAMILIES, parse_randomize, sample, table_texture

from helpers import REPO

SIZE = 96


# ---------------------------------------------------------------------- no simulator


def test_profiles_parse_with_knob_overrides():
    assert parse_randomize("none") is None
    std = parse_randomize("standard")
    assert std == PRESETS["standard"]
    tuned = parse_randomize("standard, noise_sigma=0:8, camera_tilt_deg=0, table_families=noise+cells")
    assert tuned.noise_sigma == (0.0, 8.0) and tuned.camera_tilt_deg == 0 and tuned.table_families == ("noise", "cells")
    assert CollectConfig().randomize == "standard", "collection randomizes by default"
    assert ScenarioConfig().randomize == "none", "evaluation scenes are the paper's unless asked"


@pytest.mark.parametrize("spec, says", [
    ("foo", "'foo' is not one of none, standard"),
    ("none,noise_sigma=1", "'none' takes no knobs"),
    ("standard,bogus=1", "'bogus=1': expected knob=value"),
    ("standard,noise_sigma=9:1", "noise_sigma 9:1 must satisfy"),
    ("standard,noise_sigma=loud", "'loud' is not a number"),
    ("standard,table_families=checker", "table_families checker: choose from"),
    ("standard,camera_tilt_deg=30", "camera_tilt_deg 30 is outside"),
])
def test_bad_profiles_are_one_line_errors(tmp_path, capsys, spec, says):
    with pytest.raises(FieldError, match="randomize"):
        CollectConfig(randomize=spec)
    for verb in (["collect", "--out", str(tmp_path / "new")], ["evaluate", "--policy", "random"]):
        with pytest.raises(SystemExit) as exit_info:
            sys.exit(main([*verb, "--randomize", spec]))
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--randomize" in err and says in err, err
    assert not (tmp_path / "new").exists()


def test_resume_of_an_older_collection_reads_as_unrandomized():
    old = {k: v for k, v in CollectConfig().settings().items() if k != "randomize"}
    assert CollectConfig.from_dict(old).randomize == "none"


def test_no_table_family_is_an_evaluation_texture():
    """Honest evaluation: collection tables come from other generators than every named texture."""
    assert not set(TABLE_FAMILIES) & set(TEXTURES) and set(UNSEEN_TEXTURES) <= set(TEXTURES)
    knobs = PRESETS["standard"]
    drawn = {sample(knobs, np.random.default_rng([3, k]), ["a"])["table"]["family"] for k in range(400)}
    assert drawn == set(TABLE_FAMILIES), "every family is drawn, and nothing else"
    schema = json.loads((REPO / "schemas" / "grasp_episode" / "1.json").read_text())
    families = schema["$defs"]["randomization"]["properties"]["table"]["oneOf"][1]["properties"]["family"]["enum"]
    assert families == list(TABLE_FAMILIES), "the schema lists exactly the generator families"


def test_textures_are_seeded_and_varied():
    for family in TABLE_FAMILIES:
        a = table_texture.__wrapped__(family, 7)
        assert a.shape == (128, 128, 4) and a.dtype == np.uint8
        assert np.array_equal(a, table_texture.__wrapped__(family, 7)), family
        assert not np.array_equal(a, table_texture.__wrapped__(family, 8)), family
    flat = [table_texture(f, 1)[..., :3].astype(float) for f in TABLE_FAMILIES if f not in ("plain", "gradient")]
    assert all(t.std() > 4 for t in flat), "patterned families have a pattern"


def test_records_are_schema_valid_and_bad_values_refused():
    from mgdata.episode.synthetic import synthetic_episode

    ep = synthetic_episode(0, size=32)
    rec = sample(PRESETS["standard"], np.random.default_rng(1), [o.id for o in ep.objects])
    meta = ep.meta()
    meta["scene"]["randomization"] = rec
    validate(EPISODE_SCHEMA, meta)
    back = Episode.from_meta(json.loads(json.dumps(meta)), {k: getattr(ep, k) for k in
                                                            ("pre_rgb", "pre_mask", "post_rgb", "post_mask")})
    assert back.randomization == rec
    bad = [("noise_sigma", -1.0), ("light", {**rec["light"], "direction": [0, 0, 1]}),
           ("light", {**rec["light"], "ambient": 2}), ("camera", {**rec["camera"], "tilt_deg": 9}),
           ("table", {**rec["table"], "family": "checker"}), ("objects", [{"id": "x", "colour": [2, 0, 0]}]),
           ("noise_seed", 1.5)]
    for key, value in bad:
        doc = json.loads(json.dumps(meta))
        doc["scene"]["randomization"][key] = value
        with pytest.raises(DataError, match=f"scene.randomization.{key}"):
            validate(EPISODE_SCHEMA, doc)
    doc = json.loads(json.dumps(meta))
    del doc["scene"]["randomization"]["camera"]
    with pytest.raises(DataError, match="camera"):
        validate(EPISODE_SCHEMA, doc)
    doc["scene"]["randomization"] = {**NONE, "noise_sigma": 1.0}
    with pytest.raises(DataError, match="randomization"):
        validate(EPISODE_SCHEMA, doc)


# ---------------------------------------------------------------------- real SAPIEN


@pytest.fixture(scope="module")
def shared_scene():
    """One scene alive for the whole file: SAPIEN recompiles its shaders whenever a scene is built after
    every earlier one was freed."""
    from mgrobot.sim.scene import GraspScene, SceneConfig

    return GraspScene(SceneConfig(image_size=SIZE, rest="broadest"))


@pytest.fixture
def scene(shared_scene):
    yield shared_scene
    shared_scene.appearance.reset()
    for obj in list(shared_scene.objects):
        shared_scene.remove_object(obj)


@pytest.fixture
def collectors(shared_scene):
    from mgrobot.collect import Collector

    def make(**kw):
        return Collector(CollectConfig(samples=10, image_size=SIZE, profile="fast", **kw))
    return make


@pytest.mark.sim
def test_collected_knobs_are_recorded_valid_and_deterministic(collectors):
    a, b, other = collectors(seed=3), collectors(seed=3), collectors(seed=4)
    none = collectors(seed=3, randomize="none")
    for episode_id in (0, 1):
        ea, eb, eo, en = (c.trial(episode_id) for c in (a, b, other, none))
        rec = ea.randomization
        assert rec["profile"] == "standard" and set(rec) >= {"table", "objects", "light", "camera", "noise_sigma"}
        validate(EPISODE_SCHEMA, ea.meta())
        assert all(o["source"] for o in ea.meta()["scene"]["objects"]), "every object says where its mesh came from"
        eb.stamp_ns = ea.stamp_ns
        assert episodes_equal(ea, eb), "same seed, same knobs and images"
        assert eo.randomization != rec and not np.array_equal(eo.pre_rgb, ea.pre_rgb)
        assert en.randomization == NONE
        # knobs have their own stream: the object and where it was dropped do not depend on the profile
        assert [o.id for o in en.objects] == [o.id for o in ea.objects]
        # the episode's camera is the jittered one
        assert not np.allclose(ea.camera.world_T_camera, en.camera.world_T_camera)
        assert math.isclose(ea.camera.world_T_camera[2, 3], 0.75 + rec["camera"]["height_offset"], abs_tol=1e-6)


@pytest.mark.sim
def test_none_reproduces_the_plain_scene_and_reset_restores_it(scene):
    from mgrobot.sim.objects import object_set
    from mgrobot.sim.randomize import randomize
    from mgrobot.sim.scene import GraspScene, SceneConfig

    model = object_set("blocks")[0]

    def render(scene, before=None):
        obj = scene.set_object(model)
        place_object(scene, obj, np.random.default_rng(0), xy=(0.03, -0.02), yaw=0.3)
        if before:
            before(scene)
        return scene.observe().rgb.copy(), scene.camera_record()

    plain, cam = render(GraspScene(SceneConfig(image_size=SIZE, rest="broadest")))
    same, cam2 = render(scene, lambda s: randomize(s, None, np.random.default_rng(1)))
    assert np.array_equal(plain, same) and np.array_equal(cam.world_T_camera, cam2.world_T_camera)
    randomize(scene, PRESETS["standard"], np.random.default_rng(1))
    assert np.abs(scene.observe().rgb.astype(int) - plain).mean() > 5, "standard changes the picture"
    randomize(scene, None, np.random.default_rng(1))
    assert np.array_equal(scene.observe().rgb, plain), "back to none: the configured scene, bit for bit"


@pytest.mark.sim
def test_tilted_camera_record_maps_pixels_to_the_world(scene):
    from mgrobot.sim import camera as view
    from mgrobot.sim.objects import make_box

    box = scene.set_object(make_box((0.04, 0.04, 0.02), "b"))
    place_object(scene, box, np.random.default_rng(0), xy=(0.08, 0.05), yaw=0.0)
    nominal = np.linalg.inv(scene.camera_record().world_T_camera)
    scene.appearance.set_camera(0.01, 3.0, 40.0)
    obs = scene.observe()
    top = box.pose7[:3] + [0, 0, 0.01]
    camera = scene.camera_record()
    u, v = view.world_to_pixel(camera, top)
    vs, us = np.nonzero(obs.mask(box))
    assert abs(us.mean() - u) < 1.0 and abs(vs.mean() - v) < 1.0, "the jittered record projects where the box is seen"
    uvw = scene.K @ (nominal @ np.append(top, 1.0))[:3]
    assert np.hypot(*(uvw[:2] / uvw[2] - [u, v])) > 3, "the nominal camera would miss it by pixels"
    assert np.allclose(scene.camera_record().world_T_camera, scene.world_T_camera)
    ui, vi = int(round(us.mean())), int(round(vs.mean()))
    heights = view.height_map(camera, obs.depth)
    assert abs(heights[vi, ui] - 0.02) < 0.002, "height above the table through a tilted camera"
    assert abs(float(np.median(heights[~obs.mask()]))) < 0.002, "the table reads as height 0"
    hit = view.pixel_to_world(camera, ui, vi, obs.depth[vi, ui])
    assert np.linalg.norm(hit[:2] - box.pose7[:2]) < 0.006 and abs(hit[2] - 0.02) < 0.002


@pytest.mark.sim
def test_the_recorded_table_tint_is_the_one_rendered(scene):
    """SAPIEN's shader takes a base-colour texture instead of the base colour, so the tint is baked
    into the upload: through a red tint the table keeps its red and loses green and blue, on a cached texture too."""
    from mgrobot.sim.randomize import table_texture

    texture = table_texture("plain", 0)
    table = ~scene.observe().mask()

    def mean_rgb(tint, key):
        scene.appearance.set_table(texture, tint, key=key)
        return scene.observe().rgb[table].mean(0)

    white, red = mean_rgb((1, 1, 1), "p"), mean_rgb((1, 0.25, 0.25), "p")  # the same texture key, two tints
    assert abs(red[0] - white[0]) < 3 and red[1] < 0.7 * white[1] and red[2] < 0.7 * white[2]
    assert np.allclose(mean_rgb((1, 1, 1), "p"), white, atol=0.5), "the cached upload is the untinted one"
    scene.appearance.reset()


@pytest.mark.sim
def test_pixel_noise_has_the_recorded_sigma(scene):
    from mgrobot.sim.objects import object_set

    scene.set_object(object_set("blocks")[0])
    clean = scene.observe().rgb.astype(float)
    scene.appearance.set_noise(3.0, 11)
    noisy = scene.observe().rgb.astype(float)
    assert abs((noisy - clean).std() - 3.0) < 0.3
    scene.appearance.set_noise(3.0, 11)
    assert np.array_equal(scene.observe().rgb, noisy), "the noise is drawn from its seed"


@pytest.mark.sim
@pytest.mark.slow
def test_evaluate_randomizes_only_when_asked_and_the_texture_scenario_keeps_its_table(shared_scene):
    from mgrobot.evaluation import evaluate
    from mgrobot.policy import RandomPolicy
    from mgrobot.sim.objects import object_set

    blocks = object_set("blocks")[:1]
    runs = {}
    for scenario, spec in (("singular", "none"), ("singular", "standard"), ("texture", "standard")):
        episodes = []
        cfg = ScenarioConfig(grasps=2, textures=("checker",), image_size=SIZE, profile="fast", rest="broadest",
                             randomize=spec)
        r = evaluate(RandomPolicy(0), scenario, blocks, config=cfg, on_episode=episodes.append)
        runs[scenario, spec] = (r, episodes)
        for ep in episodes:
            validate(EPISODE_SCHEMA, ep.meta())
    assert all(ep.randomization == NONE for ep in runs["singular", "none"][1]), "the paper's scenes by default"
    knobs = [ep.randomization for ep in runs["singular", "standard"][1]]
    assert knobs[0]["profile"] == "standard" and knobs[0] != knobs[1], "fresh values before every attempt"
    textured = runs["texture", "standard"][1]
    assert all(ep.randomization["table"] is None and ep.texture_id == "checker" for ep in textured)
    plain, varied = runs["singular", "none"][1][0], runs["singular", "standard"][1][0]
    assert [o.id for o in plain.objects] == [o.id for o in varied.objects]
    np.testing.assert_allclose(plain.objects[0].pose, varied.objects[0].pose, atol=1e-6,
                               err_msg="the knobs' own stream leaves the scene where an unrandomized run puts it")


@pytest.mark.sim
@pytest.mark.slow
def test_bench_randomize_reports_both_rates_and_the_ratio():
    from helpers import run_python

    out = run_python(REPO / "tools" / "bench_randomize.py", "--trials", 4, "--block", 2, "--image-size", 64,
                     check=0, timeout=300).stdout
    for start in ("none:", "standard:"):
        assert any(line.strip().startswith(start) and "trials/s" in line for line in out.splitlines()), out
    assert "ratio standard/none:" in out and "at the same physics steps" in out and "table swap:" in out
