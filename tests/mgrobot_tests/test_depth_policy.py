"""A network that sees depth, as a policy: it plans on the sensor's depth (holes and all) and runs
through ``metagrasp evaluate`` from its checkpoint, which says what it sees."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from helpers import main_code
from mgdata.errors import DataError
from mgmodel.checkpoint import make_checkpoint, save_checkpoint
from mgmodel.nets import build_model
from mgrobot.evaluation.scenarios import ScenarioConfig, Workspace
from mgrobot.policy import NetworkPolicy, PolicyObservation
from mgrobot.sim.layouts import place_object
from mgrobot.sim.objects import object_set
from mgrobot.sim.sensor import Sensor, sensor_model

SIZE = 96


@pytest.fixture(scope="module")
def realistic_view():
    ws = Workspace(ScenarioConfig(grasps=1, image_size=SIZE, profile="fast", seed=3), "grey")
    cube = ws.scene.add_object(object_set("blocks")[1])
    place_object(ws.scene, cube, np.random.default_rng(0), xy=(0.02, -0.03), yaw=0.3)
    return PolicyObservation.from_scene(ws.scene, Sensor(sensor_model("realistic"), 4))


def rgbd_net(seen: str = "rgbd"):
    torch.manual_seed(0)
    return build_model("metagrasp", "small", input=seen)


@pytest.mark.sim
def test_a_depth_network_plans_on_the_sensors_depth(realistic_view):
    obs = realistic_view
    assert obs.raw_depth is not None and (obs.raw_depth == 0).any()  # the sensor's holes reach the policy
    for seen in ("rgbd", "depth"):
        plan = NetworkPolicy(rgbd_net(seen), "network", 1).plan(obs)
        assert 0 <= plan.u < SIZE and 0 <= plan.v < SIZE and 0 <= plan.score <= 1
    holes_moved = PolicyObservation(**{**obs.__dict__, "raw_depth": np.where(obs.raw_depth > 0, obs.raw_depth + 0.05,
                                                                              0).astype(np.float32)})
    a = NetworkPolicy(rgbd_net(), "network", 1).plan(obs)
    b = NetworkPolicy(rgbd_net(), "network", 1).plan(holes_moved)
    assert (a.u, a.v, a.angle_index) == (b.u, b.v, b.angle_index)  # heights over the table: camera height cancels
    blind = PolicyObservation(**{**obs.__dict__, "raw_depth": None})
    with pytest.raises(DataError, match="no sensor depth"):
        NetworkPolicy(rgbd_net(), "network", 1).plan(blind)


@pytest.mark.sim
@pytest.mark.slow  # 8 simulated grasps: ~35 s on a loaded 2-core machine
def test_an_rgbd_checkpoint_runs_through_evaluate(tmp_path, capsys):
    net = rgbd_net()
    checkpoint = save_checkpoint(tmp_path / "rgbd.pt", make_checkpoint(
        model_config=net.config, model_state=net.state_dict(), optimizer_state={}, scheduler_state={},
        scaler_state=None, step=0, epoch=0, batch_in_epoch=0, train_config={"input": "rgbd"}, data={}, best=None,
        metrics=None))
    code = main_code(["evaluate", "--policy", "network", "--checkpoint", str(checkpoint), "--objects", "blocks",
                      "--grasps", "1", "--image-size", str(SIZE), "--profile", "fast", "--sensor", "realistic",
                      "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert code == 0, out
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert [(x["policy"], x["success"]["attempts"]) for x in doc["results"]] == [("network", 8)]
