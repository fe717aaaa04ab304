"""Every evaluation output says which policies are oracles and what the others saw through."""

from __future__ import annotations

import json

import pytest

from mgdata.errors import DataError
from mgrobot.evaluation.report import format_table, write_results
from mgrobot.evaluation.scenarios import Attempt, ScenarioConfig
from mgrobot.evaluation.stats import EvalResult, Rate
from mgrobot.policy import AntipodalOraclePolicy, AntipodalPolicy, Policy
from mgrobot.sim.sensor import Sensor, sensor_model


def _result(policy: str, oracle: bool, sensor: str = "realistic") -> EvalResult:
    attempts = [Attempt(policy, "singular", "kit", "o", i < 2, "ok" if i < 2 else "slipped", 1, 2, 0.0, 0, 0.5,
                        "grey", 0, None, 0.03, 0.001, 0.04) for i in range(4)]
    return EvalResult(policy, "singular", "kit", ScenarioConfig(sensor=sensor), attempts, objects=1, oracle=oracle)


def test_tables_and_results_mark_the_oracle(tmp_path):
    results = [_result("antipodal", False), _result("antipodal-oracle", True)]
    table = format_table(results).splitlines()
    assert table[-1] == "Sensor: realistic; ORACLE (the simulator's exact images and object masks): antipodal-oracle"
    assert format_table(results[:1]).splitlines()[-1] == "Sensor: realistic"
    json_path, _ = write_results(results, tmp_path)
    rows = json.loads(json_path.read_text())["results"]
    assert [(r["policy"], r["oracle"], r["sensor"]) for r in rows] == [
        ("antipodal", False, "realistic"), ("antipodal-oracle", True, "ideal")]



def test_an_oracle_sees_the_ideal_view_and_a_deployable_policy_the_configured_sensor_itself():
    realistic = Sensor(sensor_model("realistic"))
    assert AntipodalPolicy(0).sensor_for(realistic) is realistic  # one stream: the frame it sees is the one recorded
    seen = AntipodalOraclePolicy(0).sensor_for(realistic)
    assert seen.ideal and seen.model.name == "ideal"
    ideal = Sensor(sensor_model("ideal"))
    assert AntipodalPolicy(0).sensor_for(ideal) is ideal
    assert [_result("x", oracle, sensor).sensor for oracle in (False, True) for sensor in ("realistic", "ideal")] == [
        "realistic", "ideal", "ideal", "ideal"]


class _Blind(Policy):
    """Finds nothing to grasp, whatever it is shown (a perception that misses every object)."""

    name = "blind"

    def plan(self, obs):
        return None


@pytest.mark.sim
def test_an_object_the_sensor_misses_is_a_failed_attempt_and_under_the_ideal_view_an_error():
    from mgrobot.evaluation.evaluate import evaluate
    from mgrobot.sim.objects import object_set

    models = object_set("blocks")[:1]
    result = evaluate(_Blind(), "singular", models, config=ScenarioConfig(grasps=2, image_size=64, profile="fast"))
    assert [(a.success, a.reason, a.u) for a in result.attempts] == [(False, "unseen", -1)] * 2
    with pytest.raises(DataError, match="made no plan"):
        evaluate(_Blind(), "singular", models, config=ScenarioConfig(grasps=2, image_size=64, profile="fast",
                                                                       sensor="ideal"))


@pytest.mark.sim
@pytest.mark.parametrize("scenario", ["isolated", "clutter"])
def test_a_round_the_sensor_sees_nothing_in_costs_its_failures_and_under_the_ideal_view_ends(scenario):
    """A realistic-sensor miss in a multi-object round is a failed attempt (``unseen``, nothing executed)
    that counts against the round's failure budget; under the ideal view the round ends as ``no_plan``."""
    from mgrobot.evaluation.evaluate import evaluate
    from mgrobot.sim.objects import object_set

    models = object_set("blocks")[:2]
    budgets = dict(rounds=1, isolated_objects=2, isolated_failures=2, clutter_objects=2, clutter_failures=2,
                   image_size=64, profile="fast")
    result = evaluate(_Blind(), scenario, models, config=ScenarioConfig(**budgets))
    (r,) = result.rounds
    assert r.placed > 0 and (r.ended, r.attempts, r.removed) == ("failures", 2, 0)
    assert [(a.success, a.reason, a.u, a.object_id) for a in result.attempts] == [(False, "unseen", -1, "")] * 2
    assert result.overall == Rate(0, 2) and result.per_object() == {}  # no object charged, no '' row
    ideal = evaluate(_Blind(), scenario, models, config=ScenarioConfig(**budgets, sensor="ideal"))
    assert [(r.ended, r.attempts) for r in ideal.rounds] == [("no_plan", 0)] and not ideal.attempts
