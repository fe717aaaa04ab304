"""Object storage: collections and shards at s3:// URLs on a real S3 server (moto's, on 127.0.0.1, over HTTP),
read back by the reader verbs, and one-line refusals (exit 2) of a bad URL, a missing bucket and a silent endpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest

import s3server
from helpers import cli, free_port, run_python, write_log, write_shard
from metagrasp.cli import main
from mgdata.files import remote
from mgdata.datasets.dataset import read_collection
from mgdata.formats import iter_episodes
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrShard

s3_server, s3 = s3server.s3_server, s3server.s3  # the module's fixtures
SIZE = 64
NAMES = ["collect.json", "shard-000.part-000.mcap", "shard-000.zarr", "shard-001.part-000.mcap", "shard-001.zarr"]


@pytest.fixture
def local_collection(tmp_path):
    """A collection folder as collect leaves it: two 24-episode shards over 7 objects, one MCAP part each."""
    root = tmp_path / "coll"
    for w in range(2):
        eps = [synthetic_episode(i, seed=3, size=SIZE, traj_len=2, shard=f"shard-{w:03d}")
               for i in range(24 * w, 24 * (w + 1))]
        write_shard(root / f"shard-{w:03d}.zarr", eps, size=SIZE)
        write_log(root / f"shard-{w:03d}.part-000.mcap", eps[:3])
    sessions = [{"started": "2026-01-01T00:00:00+00:00", "episodes": 48}]
    (root / "collect.json").write_text(json.dumps({"config": {"workers": 2, "samples": 48}, "sessions": sessions}))
    (root / ".metagrasp.lock").write_text("")
    return root


@pytest.fixture
def uploaded(s3, local_collection) -> str:
    url = f"{s3}/runs/coll"
    assert remote.upload(local_collection, url, skip=(".metagrasp.lock",), last=("collect.json",)) > 0
    return url


def test_a_collection_on_s3_validates_inspects_and_trains(uploaded, local_collection, tmp_path, capsys):
    url = uploaded
    assert remote.listdir(url) == NAMES  # the lock file stays behind
    c = read_collection(url)
    assert c.shards == (f"{url}/shard-000.zarr", f"{url}/shard-001.zarr") and len(c.parts) == 2
    assert main(["validate", url]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[1].rstrip(":") for ln in lines] == [f"{url}/{n}" for n in NAMES[1:] + NAMES[:1]]
    assert all(ln.startswith("ok ") for ln in lines), lines
    assert lines[1].startswith(f"ok {url}/shard-000.zarr: zarr, 24 episodes")
    assert lines[0].startswith(f"ok {url}/shard-000.part-000.mcap: mcap, 3 episodes")
    assert main(["inspect", url, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 48
    # the bytes read back through fsspec are the ones written
    local = ZarrShard(local_collection / "shard-001.zarr").block(0, 24)
    there = ZarrShard(f"{url}/shard-001.zarr").block(0, 24)
    assert all(np.array_equal(local[k], there[k]) for k in local)
    assert [e.episode_id for e in iter_episodes(f"{url}/shard-001.part-000.mcap")] == [24, 25, 26]
    out = tmp_path / "run"
    assert main(["train", "--data", url, "--out", str(out), "--steps", "2", "--batch", "4", "--predict-episodes", "2",
                 "--no-progress"]) == 0
    import torch

    ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["step"] == 2 and ckpt["data"]["shards"] == list(c.shards)


def test_convert_and_augment_read_from_s3(uploaded, tmp_path, capsys):
    url = uploaded
    assert main(["convert", "--renumber", f"{url}/shard-000.zarr", f"{url}/shard-001.part-000.mcap",
                 str(tmp_path / "all.zarr")]) == 0
    assert "wrote 27 episodes" in capsys.readouterr().out
    assert main(["augment", "--workers", "1", f"{url}/shard-000.zarr", str(tmp_path / "aug.zarr")]) == 0
    assert "sources × 22 variants" in capsys.readouterr().out
    assert main(["validate", str(tmp_path / "aug.zarr"), str(tmp_path / "all.zarr")]) == 0


def test_convert_writes_a_shard_at_a_url_never_over_an_input_and_replaces_only_with_force(uploaded, capsys):
    dest = f"{uploaded}-all.zarr"
    assert main(["convert", uploaded, dest]) == 0
    assert main(["validate", dest]) == 0 and ": zarr, 48 episodes" in capsys.readouterr().out
    assert main(["convert", f"{uploaded}/shard-000.zarr", dest]) == 2
    assert capsys.readouterr().err.strip().endswith(f"{dest}: already exists; choose a new output path")
    assert main(["convert", "--force", f"{uploaded}/shard-000.zarr", dest]) == 0
    assert len(ZarrShard(dest)) == 24
    for src, out in ((dest, dest), (uploaded, f"{uploaded}/all.zarr")):
        assert main(["convert", "--force", src, out]) == 2
        assert f"{out}: is the input {src}; choose another output" in capsys.readouterr().err
    assert len(ZarrShard(dest)) == 24 and remote.listdir(uploaded) == NAMES


def test_an_incomplete_collection_on_s3_is_one_invalid_line(uploaded, capsys):
    fs, path = remote.filesystem(uploaded)
    fs.rm(f"{path}/shard-001.zarr", recursive=True)
    assert main(["validate", uploaded]) == 1
    assert capsys.readouterr().out == (f"INVALID {uploaded}: the manifest (2 workers) names shard-001.zarr, "
                                       f"which is missing\n")


@pytest.mark.parametrize("url, said", [
    ("s3://", "s3://: no bucket (expected s3://BUCKET/path)"),
    ("nosuch://bucket/x", "unknown storage protocol 'nosuch'"),
    ("s3://no-such-bucket-here/coll", "bucket 'no-such-bucket-here' does not exist"),
])
def test_a_bad_url_or_a_missing_bucket_is_one_line_exit_2(s3, url, said, tmp_path, capsys):
    for argv in (["validate", url], ["inspect", url], ["convert", url, str(tmp_path / "x.zarr")],
                 ["train", "--data", url, "--out", str(tmp_path / "run"), "--steps", "1"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and said in err and err.startswith(f"metagrasp {argv[0]}: error: "), err
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "run").exists()


def test_an_endpoint_that_does_not_answer_is_one_line_exit_2(s3, monkeypatch):
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{free_port()}")
    proc = cli("validate", f"{s3}/coll", check=2)
    err = proc.stderr.strip()
    assert "\n" not in err and "the storage endpoint (http://127.0.0.1:" in err and "does not answer" in err, err
    assert proc.stdout == ""


def test_upload_puts_data_before_metadata_and_the_manifest_last(s3, local_collection):
    fs, root = remote.filesystem(f"{s3}/order")
    order: list[str] = []
    put = fs.put

    def recording(lpaths, rpaths, **kw):  # the real upload, its batches noted in order
        order.extend(r[len(root) + 1:] for r in rpaths)
        return put(lpaths, rpaths, **kw)

    fs.put = recording
    try:
        remote.upload(local_collection, f"{s3}/order", skip=(".metagrasp.lock",), last=("collect.json",))
    finally:
        del fs.put
    assert order[-1] == "collect.json" and ".metagrasp.lock" not in order
    meta = [k for k, name in enumerate(order) if name.endswith("zarr.json")]
    data = [k for k, name in enumerate(order) if not name.endswith(".json")]
    assert max(data) < min(meta)
    roots = [order.index(f"shard-00{w}.zarr/zarr.json") for w in range(2)]
    assert min(roots) > max(k for k in meta if order[k].count("/") == 2)  # arrays before their group
    assert remote.listdir(f"{s3}/order") == NAMES


def test_bench_s3_reports_each_way_against_the_local_baseline():
    proc = run_python("tools/bench_s3.py", "--episodes", "16", "--size", "32", "--repeats", "1", check=0)
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("16 episodes at 32², median of 1")
    assert [ln.split("  ")[1].strip() for ln in lines[1:]] == ["write local", "write s3 direct",
                                                               "write local + upload", "read local", "read s3"]
    assert all(ln.endswith(("of write local", "of read local")) for ln in lines[1:])
