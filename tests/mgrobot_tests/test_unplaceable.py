"""An object that cannot be brought into view costs its attempts, never the run; the in-view test
reads the object's geometry, not its mesh file's frame.

Real SAPIEN at small images with the fast profile: a 3 mm cube is a real object that no camera
of these sizes can see (it covers at most one pixel, fewer than the in-view threshold), so every
placement of it is lost however it lands.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import trimesh

pytestmark = pytest.mark.sim

from mgdata.datasets.dataset import read_collection  # noqa: E402
from mgdata.verbs.validate import validate_path  # noqa: E402
from mgdata.zarr import ZarrShard  # noqa: E402
from mgrobot.collect import COLLECT_FILE, CollectConfig, collect  # noqa: E402
from mgrobot.collect.worker import Collector, WorkerStats  # noqa: E402
from mgrobot.evaluation.evaluate import evaluate  # noqa: E402
from mgrobot.policy import AntipodalPolicy  # noqa: E402
from mgrobot.evaluation.report import format_table  # noqa: E402
from mgrobot.evaluation.scenarios import ScenarioConfig  # noqa: E402
from mgrobot.sim import layouts  # noqa: E402
from mgrobot.sim.objects import make_box, object_set  # noqa: E402
from mgrobot.sim.scene import GraspScene, SceneConfig  # noqa: E402

SIZE = 96


def speck():
    return make_box((0.003, 0.003, 0.003), "speck")


def test_a_flat_object_whose_frame_lies_off_it_is_in_view_upside_down():
    """A mesh file's origin 3 cm above a plate: upside down, the origin is under the table, yet the plate shows."""
    plate = make_box((0.12, 0.06, 0.006), "plate")
    off = np.float32([0.0, 0.0, -0.03])  # the plate 3 cm under its frame
    plate = dataclasses.replace(plate, vertices=plate.vertices + off, parts=tuple(p + off for p in plate.parts),
                                mesh_hash="")
    scene = GraspScene(SceneConfig(64, rest="random"))
    obj = scene.set_object(plate)
    layouts.place_object(scene, obj, np.random.default_rng(0), quat=(0.0, 1.0, 0.0, 0.0))  # turned over about x
    assert obj.pose7[2] < -0.02, "the frame is under the table"
    assert layouts.on_table(scene, obj) and layouts.lost_why(scene, obj) is None
    obs, placed = layouts.keep_in_view(scene, obj, np.random.default_rng(1))
    assert placed == 0 and obs.mask(obj).sum() > 50


def test_an_unplaceable_object_costs_its_attempts_and_the_evaluation_goes_on():
    block = object_set("blocks")[0]
    cfg = ScenarioConfig(grasps=2, image_size=SIZE, profile="fast")
    r = evaluate(AntipodalPolicy(0), "singular", [speck(), block], config=cfg, set_name="mix")
    assert r.unplaceable == {"speck": 2}
    assert {k: v.attempts for k, v in r.per_object().items()} == {block.id: 2}
    assert r.overall.attempts == 2, "attempts not made are outside the rate's denominator"
    doc = json.loads(json.dumps(r.to_dict()))
    assert doc["unplaceable"]["attempts"] == 2 and doc["unplaceable"]["per_object"] == {"speck": 2}
    assert doc["per_object"]["speck"]["attempts"] == 0 and doc["per_object"]["speck"]["unplaceable"] == 2
    why = doc["unplaceable"]["why"]["speck"]
    assert "not in view after 5 placements" in why and "too small to see" in why
    assert "larger than the workspace" not in why
    *_, counts, _, sensor = format_table([r]).splitlines()
    assert "2 not made (unplaceable: speck 2)" in counts and sensor.startswith("Sensor:")


def _meshes(folder):
    folder.mkdir()
    trimesh.creation.box((0.003, 0.003, 0.003)).export(folder / "speck.obj")
    trimesh.creation.box((0.04, 0.05, 0.03)).export(folder / "brick.obj")
    return folder


def test_a_collector_skips_an_unplaceable_trial_and_draws_the_next(tmp_path):
    """The worker's loop in this process: every episode id still gets its episode, on the object that can be seen."""
    collector = Collector(CollectConfig(objects=str(_meshes(tmp_path / "meshes")), units="m", image_size=64, seed=1))
    stats = WorkerStats()
    episodes = [collector.episode(i, stats) for i in range(4)]
    assert [e.episode_id for e in episodes] == list(range(4)) and {e.objects[0].id for e in episodes} == {"brick"}
    assert stats.unplaceable["speck"] >= 1, "seed 1 draws the speck for one of these ids"


@pytest.mark.slow
def test_a_collection_skips_an_unplaceable_trial_and_reaches_its_count(tmp_path):
    meshes = _meshes(tmp_path / "meshes")
    out = tmp_path / "c"
    summary = collect(CollectConfig(objects=str(meshes), units="m", samples=6, workers=1, image_size=64, block=4,
                                    seed=1, out=str(out)), show_progress=False)
    assert summary.total("episodes") == 6 and summary.unplaceable.get("speck", 0) >= 1
    shard = ZarrShard(out / "shard-000.zarr")
    assert shard.episode_ids().tolist() == list(range(6))
    assert {e.objects[0].id for e in shard.iter_episodes()} == {"brick"}
    session = json.loads((out / COLLECT_FILE).read_text())["sessions"][-1]
    assert session["unplaceable"] == summary.unplaceable and session["episodes"] == 6
    assert "trials skipped: the object never came to rest in view (speck" in summary.report()
    for path in read_collection(out).files("any"):  # the manifest checked against its schema on the way
        report = validate_path(str(path))
        assert report.ok, report.line()


@pytest.mark.slow
def test_evaluate_on_ray_goes_on_past_an_unplaceable_object():
    pytest.importorskip("ray")
    from mgrobot.evaluation.engine_ray import evaluate_all_ray

    block = object_set("blocks")[0]
    cfg = ScenarioConfig(grasps=2, image_size=SIZE, profile="fast")
    [r] = evaluate_all_ray(["antipodal"], ["singular"], [("mix", [speck(), block])], cfg, progress=False)
    assert r.unplaceable == {"speck": 2} and r.overall.attempts == 2
