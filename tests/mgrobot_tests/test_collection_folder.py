"""Every reader verb on the folder ``metagrasp collect`` writes, named as the folder itself."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from helpers import cli

pytestmark = pytest.mark.sim

FLAGS = ["--objects", "blocks", "--samples", "4", "--workers", "2", "--image-size", "96", "--profile", "fast",
         "--block", "4", "--seed", "5"]  # 96², seed 5: settings test_collect knows to work
TRAIN = ["--steps", "1", "--batch", "2", "--eval-every", "1", "--save-every", "1", "--predict-episodes", "1",
         "--no-progress", "--threads", "1"]


@pytest.fixture(scope="module")
def collection(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("collect") / "data"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("METAGRASP_PROGRESS_SECONDS", "0")  # a line per episode, as a long run's log gets them
        proc = cli("collect", "--out", out, *FLAGS, check=0)
    assert "collecting: episode 4/4 (100 %)" in proc.stderr, proc.stderr  # progress in a log file, not a bar
    return out


@pytest.mark.slow  # ≈ 30 s of CPU: seven verbs, each a fresh process; the test below keeps the folder's refusal
def test_every_verb_takes_the_collection_folder(collection, tmp_path):
    d = str(collection)
    proc = cli("validate", d, check=0)
    lines = proc.stdout.splitlines()
    assert len(lines) == 5 and all(ln.startswith("ok ") for ln in lines), proc.stdout
    assert lines[-1].startswith(f"ok {d}/collect.json: manifest") and "2 shards, 2 parts" in lines[-1]
    proc = cli("inspect", d, check=0)
    assert f"{d}: collection of 2 shards and 2 MCAP parts" in proc.stdout and "episodes      4" in proc.stdout
    assert "wrote 4 episodes" in cli("convert", d, tmp_path / "all.zarr", check=0).stdout
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("METAGRASP_PROGRESS_SECONDS", "0")
        proc = cli("augment", d, tmp_path / "aug.zarr", check=0)
    assert "wrote 88 samples" in proc.stdout and "augmenting: sample 88/88 (100 %)" in proc.stderr
    cli("train", "--data", d, "--out", tmp_path / "run", *TRAIN, check=0)
    assert "logged 4 episodes" in cli("view", d, "--save", tmp_path / "x.rrd", check=0).stdout
    assert (tmp_path / "x.rrd").stat().st_size > 0
    assert "replayed 2 trials" in cli("replay", d, "--trials", "2", "--save", tmp_path / "r.rrd", check=0).stdout


def test_a_folder_missing_a_shard_is_one_line_and_nothing_written(collection, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(collection, broken)
    shutil.rmtree(broken / "shard-001.zarr")
    expected = f"{broken}: the manifest (2 workers) names shard-001.zarr, which is missing"
    proc = cli("validate", broken)
    assert proc.returncode == 1 and proc.stdout == f"INVALID {expected}\n"
    for argv in (["convert", broken, tmp_path / "o.zarr"], ["augment", broken, tmp_path / "a.zarr"],
                 ["train", "--data", broken, "--out", tmp_path / "run", *TRAIN],
                 ["view", broken, "--save", tmp_path / "x.rrd"], ["inspect", broken],
                 ["replay", broken, "--save", tmp_path / "r.rrd"]):
        proc = cli(*argv)
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert proc.returncode == 2 and len(lines) == 1 and lines[0].endswith(expected), (argv, proc.stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken"]
