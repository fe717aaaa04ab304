"""``collect --out s3://…``: collected in a local stage, uploaded when the run ends (collect.json last), resumed
from what the bucket holds; training reads it back. A real S3 server (moto's, on 127.0.0.1) throughout."""

from __future__ import annotations

import json
import os
import signal
import subprocess

import pytest

import s3server
from helpers import cli, logged_count, sigkill, start_python, wait_for
from mgdata.files import remote
from mgdata.errors import DataError
from mgdata.zarr import ZarrShard
from mgrobot.collect.stage import open_stage, publish

s3_server, s3 = s3server.s3_server, s3server.s3  # the module's fixtures
FLAGS = ["--objects", "train", "--samples", "16", "--workers", "1", "--profile", "fast", "--image-size", "96"]
SMALL = ["--objects", "train", "--samples", "4", "--profile", "fast", "--image-size", "96"]
TRAIN = ["--steps", "2", "--batch", "2", "--eval-every", "1", "--save-every", "1", "--predict-episodes", "1",
         "--no-progress", "--threads", "1"]


def _seed(url: str, tmp_path) -> None:
    """A remote 'collection': a manifest and one data file."""
    d = tmp_path / "seed"
    (d / "shard-000.zarr").mkdir(parents=True)
    (d / "shard-000.zarr" / "zarr.json").write_text("{}")
    (d / "collect.json").write_text(json.dumps({"config": {"workers": 1, "samples": 4}, "sessions": []}))
    remote.upload(d, url, last=("collect.json",))


def test_a_stage_downloads_on_resume_and_uploads_only_what_changed(s3, tmp_path):
    url = f"{s3}/staged"
    empty = open_stage(url, resume=False)
    assert os.listdir(empty.folder) == [] and empty.temporary and empty.discard_if_unused()
    assert not os.path.exists(empty.folder)
    _seed(url, tmp_path)
    with pytest.raises(DataError, match=r"^s3://metagrasp-test/staged: not empty; pass --resume"):
        open_stage(url, resume=False)
    stage = open_stage(url, resume=True, stage=tmp_path / "stage")
    assert sorted(os.listdir(stage.folder)) == ["collect.json", "shard-000.zarr"] and not stage.changed()
    (tmp_path / "stage" / "shard-000.part-000.mcap").write_bytes(b"new")
    files, sent, _ = publish(stage)
    assert (files, sent) == (1, 3) and os.path.isdir(stage.folder)  # a --stage of the user's own stays
    assert remote.read_bytes(f"{url}/shard-000.part-000.mcap") == b"new"
    with pytest.raises(DataError, match="--stage .*: not empty; pass --resume"):
        open_stage(f"{s3}/new", resume=False, stage=tmp_path / "stage")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "collect.json").write_text(json.dumps({"config": {"workers": 2}}))
    with pytest.raises(DataError, match="holds another collection than"):
        open_stage(url, resume=True, stage=tmp_path / "other")
    (tmp_path / "loose").mkdir()
    (tmp_path / "loose" / "x.bin").write_bytes(b"x")
    remote.upload(tmp_path / "loose", f"{s3}/loose")
    with pytest.raises(DataError, match="holds no collect.json, so it is no collection to resume"):
        open_stage(f"{s3}/loose", resume=True)


def test_view_reads_a_collection_and_an_mcap_log_at_a_url(s3, tmp_path, capsys):
    from helpers import write_log, write_shard
    from metagrasp.cli import main
    from mgdata.episode.synthetic import synthetic_episode

    d = tmp_path / "coll"
    eps = [synthetic_episode(i, seed=2, size=32, traj_len=2, shard="shard-000") for i in range(3)]
    write_shard(d / "shard-000.zarr", eps, size=32)
    write_log(d / "shard-000.part-000.mcap", eps)
    (d / "collect.json").write_text(json.dumps({"config": {"workers": 1}, "sessions": [{"episodes": 3}]}))
    remote.upload(d, f"{s3}/view", last=("collect.json",))
    for arg in (f"{s3}/view", f"{s3}/view/shard-000.part-000.mcap"):
        assert main(["view", arg, "--save", str(tmp_path / "v.rrd"), "--force"]) == 0
        assert "logged 3 episodes" in capsys.readouterr().out and (tmp_path / "v.rrd").stat().st_size > 0


def test_collect_refuses_a_bad_out_url_in_one_line_before_any_scene(s3, tmp_path):
    for out, said in [("s3://no-such-bucket-here/c", "bucket 'no-such-bucket-here' does not exist"),
                      ("s3://", "no bucket"), ("nosuch://b/c", "unknown storage protocol")]:
        proc = cli("collect", "--out", out, "--samples", "2", check=2)
        err = proc.stderr.strip()
        assert "\n" not in err and said in err, err
    proc = cli("collect", "--out", tmp_path / "local", "--stage", tmp_path / "st", "--samples", "2", check=2)
    assert "--stage: only with an object-store --out" in proc.stderr
    assert not (tmp_path / "local").exists() and not (tmp_path / "st").exists()


@pytest.mark.sim
def test_a_small_collection_into_s3_is_uploaded_whole_and_valid(s3):
    """The fast path of the default suite: 4 episodes collected, uploaded (collect.json last), validated there."""
    url = f"{s3}/small"
    proc = cli("collect", *SMALL, "--out", url, check=0)
    assert f"collected 4 episodes into {url}" in proc.stdout and f"MiB) to {url} in" in proc.stdout
    assert remote.listdir(url) == ["collect.json", "shard-000.part-000.mcap", "shard-000.zarr"]
    proc = cli("validate", url, check=0)
    assert proc.stdout.count("ok ") == 3 and ": zarr, 4 episodes" in proc.stdout, proc.stdout


@pytest.mark.sim
@pytest.mark.slow  # ≈ 35 s: 16 trials, 2 training steps, a resumed run
def test_collect_into_s3_then_train_from_it_and_resume(s3, tmp_path):
    url = f"{s3}/c"
    proc = cli("collect", *FLAGS, "--out", url, check=0)
    assert f"collected 16 episodes into {url}" in proc.stdout and f"MiB) to {url} in" in proc.stdout
    assert remote.listdir(url) == ["collect.json", "shard-000.part-000.mcap", "shard-000.zarr"]
    proc = cli("train", "--data", url, "--out", tmp_path / "run", *TRAIN, check=0)
    assert "step 2: val_loss" in proc.stdout and (tmp_path / "run" / "last.pt").is_file()
    # --resume downloads the collection, finds it complete, and uploads only the new record (collect.json)
    proc = cli("collect", "--out", url, "--resume", check=0)
    assert "collected 16 episodes" in proc.stdout and "uploaded 1 files" in proc.stdout, proc.stdout
    doc = json.loads(remote.read_bytes(f"{url}/collect.json"))
    assert len(doc["sessions"]) == 2 and doc["sessions"][1]["collected"] == 0
    assert cli("validate", url, check=0).stdout.count("ok ") == 3


@pytest.mark.sim
@pytest.mark.slow  # ≈ 40 s: a run stopped mid-way, then resumed from its stage
def test_a_stopped_run_keeps_its_stage_uploads_nothing_and_resumes_from_it(s3, tmp_path):
    url, stage = f"{s3}/stopped", tmp_path / "stage"
    argv = ["collect", "--objects", "train", "--samples", "60", "--profile", "fast", "--image-size", "96"]
    proc = start_python("-m", "metagrasp.cli", *argv, "--out", url, "--stage", stage, stdout=subprocess.PIPE,
                        stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        wait_for(proc, lambda: logged_count(stage) >= 5, timeout=120, what="collect")
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        sigkill(proc, group=True)
    assert proc.returncode == 130, err
    assert f"stopped before the upload to {url}; its files are kept in {stage}: run again with --resume --stage " \
           f"{stage}" in err
    assert remote.listdir(url) == []  # nothing half-uploaded
    proc = cli("collect", "--out", url, "--resume", "--stage", stage, check=0)
    assert "collected 60 episodes" in proc.stdout and "recovered" in proc.stdout, proc.stdout
    assert remote.listdir(url) == ["collect.json", "shard-000.part-000.mcap", "shard-000.part-001.mcap",
                                   "shard-000.zarr"]  # one MCAP part per session
    ids = ZarrShard(f"{url}/shard-000.zarr").episode_ids()
    assert sorted(ids.tolist()) == list(range(60))
    assert cli("validate", url, check=0).stdout.count("ok ") == 4
