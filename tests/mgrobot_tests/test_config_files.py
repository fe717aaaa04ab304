"""``--config`` on collect and evaluate: a run's own record (collect.json, DIR/config.json) loads
back into the same resolved options, flags given beside it win, and an unknown key is one line."""

from __future__ import annotations

import json

import pytest

from helpers import main_code
from mgrobot.collect import COLLECT_FILE

pytestmark = pytest.mark.sim

COLLECT = ["--objects", "blocks", "--samples", "2", "--image-size", "32", "--randomize", "none", "--sensor", "ideal",
           "--seed", "4", "--block", "2"]


def recorded(folder) -> dict:
    return json.loads((folder / COLLECT_FILE).read_text())["config"]


@pytest.mark.slow
def test_collect_json_loads_back_as_the_same_collection(tmp_path, capsys):
    first, again = tmp_path / "first", tmp_path / "again"
    assert main_code(["collect", *COLLECT, "--out", str(first)]) == 0
    assert main_code(["collect", "--config", str(first / COLLECT_FILE), "--seed", "5", "--out", str(again)]) == 0
    assert recorded(again) == {**recorded(first), "seed": 5}  # the flag given beside it wins
    capsys.readouterr()
    (tmp_path / "plain.json").write_text(json.dumps(recorded(first)))  # the config object alone
    assert main_code(["collect", "--config", str(tmp_path / "plain.json"), "--samples", "0", "--out",
                      str(tmp_path / "y")]) == 2
    assert "--samples: must be ≥ 1, got 0" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text(json.dumps({**recorded(first), "colour": "red"}))
    assert main_code(["collect", "--config", str(tmp_path / "bad.json"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown keys colour" in err and not (tmp_path / "x").exists()


@pytest.mark.slow
def test_an_evaluations_config_json_loads_back_as_the_same_options(tmp_path, capsys):
    first, again = tmp_path / "first", tmp_path / "again"
    argv = ["--policy", "random", "--objects", "blocks", "--grasps", "1", "--image-size", "48", "--sensor", "ideal"]
    assert main_code(["evaluate", *argv, "--out", str(first)]) == 0
    resolved = json.loads((first / "config.json").read_text())
    assert resolved["policy"] == ["random"] and resolved["image_size"] == 48 and resolved["sensor"] == "ideal"
    assert main_code(["evaluate", "--config", str(first / "config.json"), "--out", str(again)]) == 0
    assert json.loads((again / "config.json").read_text()) == resolved
    first_results = json.loads((first / "results.json").read_text())["results"]
    again_results = json.loads((again / "results.json").read_text())["results"]
    assert [r["success"] for r in again_results] == [r["success"] for r in first_results]  # the same scenes
    capsys.readouterr()
    (tmp_path / "bad.json").write_text(json.dumps({**resolved, "zoom": 2}))
    assert main_code(["evaluate", "--config", str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown keys zoom" in err
