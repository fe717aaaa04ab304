"""``--config`` on view and replay: which episodes to show come from a JSON file, the flags given
beside it win, and an unknown key or a value out of bounds is one line before anything is opened."""

from __future__ import annotations

import json

import pytest
from rerun.chunk import RrdReader

from helpers import main_code, write_log, write_shard
from mgdata.episode.synthetic import synthetic_episode

EPISODES = [synthetic_episode(i, size=32) for i in range(12)]
FAILED = [e.episode_id for e in EPISODES if not e.grasp.success]


def rows(path, entity="/pre/rgb") -> int:
    return sum(c.num_rows for c in RrdReader(str(path)).stream() if c.entity_path == entity)


def trials_in(path) -> set[str]:
    return {p.split("/")[2] for p in (c.entity_path for c in RrdReader(str(path)).stream())
            if p.count("/") >= 2 and "/trial_" in p}


def test_view_takes_its_config_and_a_given_flag_wins(tmp_path, capsys):
    assert len(FAILED) >= 3
    shard = tmp_path / "s.zarr"
    write_shard(shard, EPISODES, size=32)
    config = tmp_path / "view.json"
    config.write_text(json.dumps({"label": "failure", "limit": 1}))
    out = tmp_path / "v.rrd"
    assert main_code(["view", str(shard), "--config", str(config), "--limit", "3", "--save", str(out)]) == 0
    assert capsys.readouterr().out.strip() == f"logged 3 episodes to {out}"  # the flag's limit, the file's label
    assert rows(out) == 3


def test_replay_takes_its_config_and_a_given_flag_wins(tmp_path, capsys):
    log = write_log(tmp_path / "t.mcap", EPISODES)
    config = tmp_path / "replay.json"
    config.write_text(json.dumps({"label": "failure", "trials": 1, "episodes": "0-11"}))
    out = tmp_path / "r.rrd"
    assert main_code(["replay", str(log), "--config", str(config), "--trials", "2", "--save", str(out)]) == 0
    assert trials_in(out) == {f"trial_{i}" for i in FAILED[:2]}


@pytest.mark.parametrize("verb", ["view", "replay"])
@pytest.mark.parametrize("doc, says", [({"label": "failure", "zoom": 2}, "unknown keys zoom"),
                                       ({"episodes": "4-x"}, "--episodes: '4-x' is not an id"),
                                       ({"label": "maybe"}, "--label: 'maybe' is not one of failure, success")])
def test_a_bad_config_is_one_line_and_writes_nothing(tmp_path, capsys, verb, doc, says):
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    out = tmp_path / "v.rrd"
    assert main_code([verb, str(tmp_path / "missing"), "--config", str(tmp_path / "bad.json"), "--save", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err and not out.exists()
