"""Every evaluation output says which policies are oracles and what the others saw through."""

from __future__ import annotations

import json

from mgrobot.evaluation.report import format_table, write_results
from mgrobot.evaluation.scenarios import Attempt, ScenarioConfig
from mgrobot.evaluation.stats import EvalResult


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

