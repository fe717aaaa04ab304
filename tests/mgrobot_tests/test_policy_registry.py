"""A policy added from outside the package: one class, one config dataclass, one register_policy call.

It then evaluates through the real ``metagrasp evaluate`` entry point and collects on-policy data
through the real collection worker, in real SAPIEN scenes at 64² (in this process: the toy is
registered here, and a spawned worker would not have imported this file).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

pytestmark = pytest.mark.sim

from helpers import main_code  # noqa: E402
from mgdata.zarr import ZarrShard  # noqa: E402
from mgrobot.collect import CollectConfig, collect_worker  # noqa: E402
from mgrobot.errors import FieldError  # noqa: E402
from mgrobot.policy import (GraspPlan, Policy, PolicyObservation, make_policy, policy_names,  # noqa: E402
                            policy_options, register_policy)
from mgdata.episode.records import angle_of_index  # noqa: E402

SIZE = 64


@dataclass(frozen=True)
class CentreConfig:
    bin: int = 5  # the angle bin every grasp closes along


def centre_pixel(mask: np.ndarray) -> tuple[int, int]:
    """The mask pixel nearest the mask's centroid."""
    vs, us = np.nonzero(mask)
    k = int(np.argmin((us - us.mean()) ** 2 + (vs - vs.mean()) ** 2))
    return int(us[k]), int(vs[k])


class CentrePolicy(Policy):
    """The toy: the perceived pixel nearest the centroid of everything seen, at one fixed bin."""

    name = "toy-centre"

    def __init__(self, seed, config: CentreConfig):
        super().__init__(seed)
        self.config = config

    def plan(self, obs: PolicyObservation) -> GraspPlan | None:
        if not obs.mask.any():
            return None
        u, v = centre_pixel(obs.mask)
        return GraspPlan(u, v, angle_of_index(self.config.bin), 1.0, {"toy": True})


register_policy("toy-centre", CentrePolicy, CentreConfig)


def test_the_registry_builds_a_policy_from_its_own_options():
    assert "toy-centre" in policy_names() and policy_options("toy-centre") == ("bin",)
    policy = make_policy("toy-centre", 1, bin=3, tta="flip", checkpoint="elsewhere.pt")  # others' options: left out
    assert isinstance(policy, CentrePolicy) and policy.config == CentreConfig(bin=3)
    assert make_policy("antipodal", 0, candidates=7, bin=3).config.candidates == 7
    with pytest.raises(TypeError, match="no registered policy takes candidate"):
        make_policy("antipodal", 0, candidate=7)
    with pytest.raises(ValueError, match="registered already"):
        register_policy("toy-centre", CentrePolicy, CentreConfig)
    with pytest.raises(TypeError, match="not a dataclass"):
        register_policy("toy-other", CentrePolicy, dict)
    with pytest.raises(FieldError, match="only with --policy network or mag"):
        CollectConfig(policy="toy-centre", tta="flip")


def test_evaluate_runs_the_registered_policy(tmp_path, capsys):
    code = main_code(["evaluate", "--policy", "toy-centre", "random", "--objects", "blocks", "--grasps", "1",
                  "--image-size", str(SIZE), "--profile", "fast", "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert code == 0, out
    assert [c.strip() for c in out.splitlines()[1].split("|")] == ["Set", "toy-centre", "random"]
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    toy = [r for r in doc["results"] if r["policy"] == "toy-centre"]
    assert toy and toy[0]["success"]["attempts"] >= 1
    assert all(a["extras"] == {"toy": True} and a["angle_index"] == 5 for a in toy[0]["attempts"])


def test_on_policy_collection_grasps_where_the_registered_policy_points(tmp_path):
    out = tmp_path / "toy"
    cfg = CollectConfig(samples=3, image_size=SIZE, block=4, seed=2, profile="fast", policy="toy-centre",
                        out=str(out))
    result = collect_worker(cfg.to_dict(), 0, range(3), str(out))
    assert result["episodes"] == 3
    episodes = list(ZarrShard(out / "shard-000.zarr").iter_episodes())
    assert len(episodes) == 3
    for e in episodes:  # the toy's plan on the image the trial saw: one object, so its mask is the union
        assert (e.grasp.u, e.grasp.v, e.grasp.angle_index) == (*centre_pixel(e.pre_mask), 5)
        assert e.trainable and e.collector == "cgs"
