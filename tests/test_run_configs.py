"""``--config`` on demo, recipe and reproduce: each run records its options in DIR/config.json before
its first step, a file's options load back with the flags given beside it winning, and an unknown
key or a value out of bounds is one line with no DIR made.

The runs are stopped by their first step: a collection asked for more workers than episodes is
refused before any simulation, after the options were recorded."""

from __future__ import annotations

import json

import pytest

from helpers import main_code

TOO_MANY = str(10**6)  # more workers than any scale collects episodes: collect refuses them at once
RUNS = {"demo": ({"samples": 64, "steps": 7, "seed": 3}, "samples", 64),
        "recipe": ({"scale": "tiny", "steps": 7, "seed": 3}, "samples", 16),
        "reproduce": ({"scale": "tiny", "table": ["2"], "seed": 3}, "seed", 0)}


@pytest.mark.parametrize("verb", RUNS)
def test_a_run_records_its_options_and_a_given_flag_wins(tmp_path, capsys, verb):
    doc, _, _ = RUNS[verb]
    (tmp_path / "in.json").write_text(json.dumps({**doc, "workers": 1}))
    out = tmp_path / "run"
    code = main_code([verb, "--config", str(tmp_path / "in.json"), "--workers", TOO_MANY, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and f"{verb} step" in err and "--workers" in err  # stopped by its first step's refusal
    recorded = json.loads((out / "config.json").read_text())
    assert recorded == {**recorded, **doc, "workers": 10**6, "out": str(out)}  # the file's, the flags over it
    again = tmp_path / "again"
    main_code([verb, "--config", str(out / "config.json"), "--out", str(again)])
    assert json.loads((again / "config.json").read_text()) == {**recorded, "out": str(again)}


@pytest.mark.parametrize("verb", RUNS)
def test_a_bad_config_is_one_line_and_makes_no_folder(tmp_path, capsys, verb):
    _, field, low = RUNS[verb]
    for doc, says in (({"colour": "red"}, "unknown keys colour"),
                      ({field: low - 1}, f"--{field.replace('_', '-')}: must be ≥ {low}, got {low - 1}")):
        (tmp_path / "bad.json").write_text(json.dumps(doc))
        argv = ["--config", str(tmp_path / "bad.json"), "--workers", TOO_MANY, "--out", str(tmp_path / "run")]
        assert main_code([verb, *argv]) == 2  # (were the file taken, its first step would stop the run)
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and says in err and not (tmp_path / "run").exists()
