"""The mgdata verbs through the real console entry point: round trips, kills, and every bad input."""

import json
import os
import shutil
import signal
import subprocess
import textwrap
import time

import numpy as np
import pytest
import zarr

from mgdata.formats import write_episodes
from mgdata.mcap import McapReader, TruncatedMcapWarning, read_mcap
from mgdata.migrate import rewrite_mcap
from mgdata.episode.records import episodes_equal
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrShard

from helpers import REPO, cli, sigkill

FIXTURES = REPO / "tests" / "fixtures" / "v1_0"


def assert_one_line_error(proc):
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr
    err = [line for line in proc.stderr.splitlines() if line.strip()]
    out = [line for line in proc.stdout.splitlines() if line.startswith("INVALID")]
    assert len(err) == 1 or len(out) >= 1, proc.stdout + proc.stderr


@pytest.fixture
def episodes():
    return [synthetic_episode(i, seed=3, size=64, depth=(i % 2 == 0)) for i in range(6)]


@pytest.fixture
def episodes_nodepth():
    return [synthetic_episode(i, seed=3, size=64) for i in range(10)]


def test_round_trip_mcap_zarr_mcap(tmp_path, episodes_nodepth):
    src = tmp_path / "a.mcap"
    write_episodes(str(src), episodes_nodepth)
    cli("convert", src, tmp_path / "b.zarr", check=0)
    cli("convert", tmp_path / "b.zarr", tmp_path / "c.mcap", check=0)
    back = list(read_mcap(tmp_path / "c.mcap"))
    assert len(back) == len(episodes_nodepth)
    assert all(episodes_equal(a, b) for a, b in zip(episodes_nodepth, back, strict=True))
    via_zarr = list(ZarrShard(str(tmp_path / "b.zarr")).iter_episodes())
    assert all(episodes_equal(a, b) for a, b in zip(episodes_nodepth, via_zarr, strict=True))
    assert ZarrShard(str(tmp_path / "b.zarr")).attrs["shard"] == "b.zarr"


def test_round_trip_with_depth(tmp_path):
    eps = [synthetic_episode(i, size=48, depth=True) for i in range(4)]
    write_episodes(str(tmp_path / "d.mcap"), eps)
    cli("convert", tmp_path / "d.mcap", tmp_path / "d.zarr", check=0)
    cli("convert", tmp_path / "d.zarr", tmp_path / "e.mcap", check=0)
    assert all(episodes_equal(a, b) for a, b in zip(eps, read_mcap(tmp_path / "e.mcap"), strict=True))


def test_several_shards_into_one(tmp_path):
    a = [synthetic_episode(i, size=32) for i in range(5)]
    b = [synthetic_episode(i, size=32) for i in range(5, 9)]
    write_episodes(str(tmp_path / "a.zarr"), a)
    write_episodes(str(tmp_path / "b.mcap"), b)
    cli("convert", tmp_path / "a.zarr", tmp_path / "b.mcap", tmp_path / "all.zarr", check=0)
    merged = list(ZarrShard(str(tmp_path / "all.zarr")).iter_episodes())
    assert [e.episode_id for e in merged] == list(range(9))
    assert all(episodes_equal(x, y) for x, y in zip(a + b, merged, strict=True))


def test_validate_and_inspect(tmp_path, episodes_nodepth):
    write_episodes(str(tmp_path / "a.zarr"), episodes_nodepth)
    out = cli("validate", tmp_path / "a.zarr", check=0).stdout
    assert out.startswith("ok ") and "10 episodes" in out
    grid = tmp_path / "sheet.png"
    proc = cli("inspect", tmp_path / "a.zarr", "--grid", grid, "-n", "4", "--json", check=0)
    stats = json.loads(proc.stdout)
    pos = sum(e.label for e in episodes_nodepth)
    assert stats["episodes"] == 10 and stats["positives"] == pos and stats["negatives"] == 10 - pos
    import cv2
    img = cv2.imread(str(grid))
    assert img is not None and img.shape[0] >= 100 and img.std() > 5


def test_every_verb_has_help():
    for verb in ("validate", "inspect", "convert", "migrate"):
        proc = cli(verb, "--help", check=0)
        assert "usage: metagrasp" in proc.stdout


# --- bad input: one line, exit code != 0, no traceback, nothing written -------------------------

def test_garbage_file(tmp_path):
    bad = tmp_path / "garbage.mcap"
    bad.write_bytes(os.urandom(1000))
    for verb in ("validate", "inspect"):
        assert_one_line_error(cli(verb, bad))
    proc = cli("convert", bad, tmp_path / "out.zarr")
    assert_one_line_error(proc)
    assert not list(tmp_path.glob("out.zarr*"))


def test_truncated_mcap_warns_and_convert_keeps_complete_episodes(tmp_path, episodes_nodepth):
    src = tmp_path / "a.mcap"
    write_episodes(str(src), episodes_nodepth)
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    proc = cli("validate", cut)
    assert proc.returncode == 1 and "truncated" in proc.stdout and "Traceback" not in proc.stderr
    with pytest.warns(TruncatedMcapWarning, match="truncated"):
        n = sum(1 for _ in McapReader(cut).episodes())
    assert 0 < n < 10
    cli("convert", cut, tmp_path / "rescued.zarr", check=0)
    assert len(ZarrShard(str(tmp_path / "rescued.zarr"))) == n


def test_zarr_missing_array(tmp_path, episodes_nodepth):
    write_episodes(str(tmp_path / "a.zarr"), episodes_nodepth)
    shutil.rmtree(tmp_path / "a.zarr" / "post_rgb")
    proc = cli("validate", tmp_path / "a.zarr")
    assert_one_line_error(proc)
    assert "post_rgb" in proc.stdout and "missing" in proc.stdout


def _edit_attrs(path, **changes):
    g = zarr.open_group(str(path), mode="r+", zarr_format=3)
    g.attrs.update(changes)


def test_zarr_wrong_schema_and_newer_major(tmp_path, episodes_nodepth):
    for name, change, expect in [("s.zarr", {"schema": "lerobot.dataset"}, "expected 'metagrasp.dataset'"),
                                 ("v.zarr", {"schema_version": "2.0"}, "newer")]:
        write_episodes(str(tmp_path / name), episodes_nodepth)
        _edit_attrs(tmp_path / name, **change)
        for verb in ("validate", "inspect", "migrate"):
            proc = cli(verb, tmp_path / name)
            assert_one_line_error(proc)
            assert expect in proc.stdout + proc.stderr


def test_mcap_wrong_schema_and_newer_major(tmp_path, episodes_nodepth):
    src = tmp_path / "a.mcap"
    write_episodes(str(src), episodes_nodepth)
    for name, change, expect in [("s.mcap", {"schema": "x"}, "expected 'metagrasp.grasp_episode'"),
                                 ("v.mcap", {"schema_version": "2.0"}, "newer")]:
        rewrite_mcap(str(src), str(tmp_path / name), lambda d, c=change: {**d, **c})
        for verb in ("validate", "inspect", "migrate"):
            proc = cli(verb, tmp_path / name)
            assert_one_line_error(proc)
            assert expect in proc.stdout + proc.stderr


@pytest.mark.parametrize("field, value, expect", [
    ("u", 9999, "outside the 64x64 image"), ("angle_index", 16, "angle_index"), ("v", -1, "grasp.v"),
])
def test_out_of_range_pixel_and_angle(tmp_path, episodes_nodepth, field, value, expect):
    src = tmp_path / "a.mcap"
    write_episodes(str(src), episodes_nodepth)
    bad = tmp_path / "bad.mcap"

    def corrupt(doc):
        if doc["episode_id"] == 4:
            doc = {**doc, "grasp": {**doc["grasp"], field: value}}
        return doc

    rewrite_mcap(str(src), str(bad), corrupt)
    proc = cli("validate", bad)
    assert_one_line_error(proc)
    assert expect in proc.stdout
    proc = cli("convert", bad, tmp_path / "out.zarr")
    assert_one_line_error(proc)
    assert expect in proc.stderr
    assert not list(tmp_path.glob("out.zarr*")), "a failed convert must leave nothing behind"


def test_zarr_bad_row_is_listed(tmp_path, episodes_nodepth):
    write_episodes(str(tmp_path / "a.zarr"), episodes_nodepth)
    g = zarr.open_group(str(tmp_path / "a.zarr"), mode="r+", zarr_format=3)
    metas = list(g["meta"][:10])
    doc = json.loads(metas[7])
    doc["grasp"]["angle_index"] = 42
    metas[7] = json.dumps(doc)
    g["meta"][:10] = np.array(metas, dtype=object)
    proc = cli("validate", tmp_path / "a.zarr")
    assert proc.returncode == 1 and "1 bad rows: #7" in proc.stdout and "angle_index" in proc.stdout


def test_wrong_image_dtype(tmp_path, episodes_nodepth):
    write_episodes(str(tmp_path / "a.zarr"), episodes_nodepth)
    g = zarr.open_group(str(tmp_path / "a.zarr"), mode="r+", zarr_format=3)
    del g["pre_rgb"]
    g.create_array("pre_rgb", shape=(10, 64, 64, 3), dtype="float32")
    proc = cli("validate", tmp_path / "a.zarr")
    assert_one_line_error(proc)
    assert "pre_rgb" in proc.stdout and "float32" in proc.stdout


def test_bad_flags():
    for args in (["inspect", "x", "-n", "0"], ["convert", "--to", "hdf5", "a", "b"], ["nosuchverb"]):
        proc = cli(*args)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_convert_refuses_existing_output(tmp_path, episodes_nodepth):
    write_episodes(str(tmp_path / "a.mcap"), episodes_nodepth)
    (tmp_path / "b.zarr").mkdir()
    proc = cli("convert", tmp_path / "a.mcap", tmp_path / "b.zarr")
    assert_one_line_error(proc)
    assert "already exists" in proc.stderr


# --- migration chain from the frozen 1.0 fixtures ------------------------------------------------

@pytest.mark.parametrize("name", ["episodes.mcap", "episodes.zarr"])
def test_migrate_chain_from_fixture(tmp_path, name):
    src = FIXTURES / name
    old = tmp_path / name
    (shutil.copytree if src.is_dir() else shutil.copyfile)(src, old)
    proc = cli("validate", old)
    assert proc.returncode == 1 and "metagrasp migrate" in proc.stdout
    out = cli("migrate", old, "--dry-run", check=0).stdout
    assert "v1.0 → v1.1" in out
    migrated = tmp_path / ("new-" + name)
    cli("migrate", old, "--out", migrated, check=0)
    assert cli("validate", old).returncode == 1, "--out must leave the original as it was"
    assert cli("validate", migrated, check=0).stdout.startswith("ok")
    cli("migrate", old, check=0)
    assert cli("validate", old, check=0).stdout.startswith("ok")
    fresh = [synthetic_episode(i, seed=7, size=32, shard="fixture-v1_0") for i in range(3)]
    from mgdata.formats import iter_episodes
    back = list(iter_episodes(str(old)))
    assert all(episodes_equal(a, b) for a, b in zip(fresh, back, strict=True)) and len(back) == 3
    assert "nothing to do" in cli("migrate", old, check=0).stdout


def test_migrate_shard_whose_episodes_alone_are_old(tmp_path):
    from mgdata.migrate import HOPS

    write_episodes(str(tmp_path / "a.zarr"), [synthetic_episode(i, size=32) for i in range(3)])
    g = zarr.open_group(str(tmp_path / "a.zarr"), mode="r+", zarr_format=3)
    old = []
    for s in g["meta"][:3]:
        doc = json.loads(s)
        doc["trajectory"].pop("object_pose")
        old.append(json.dumps({**doc, "schema_version": "1.1"}))
    g["meta"][:3] = np.array(old, dtype=object)
    assert ("metagrasp.grasp_episode", "1.1") in HOPS
    assert "metagrasp migrate" in cli("validate", tmp_path / "a.zarr").stdout
    assert "v1.1 → v1.2" in cli("migrate", tmp_path / "a.zarr", check=0).stdout
    assert cli("validate", tmp_path / "a.zarr", check=0).stdout.startswith("ok")


# --- a writer killed mid-stream ------------------------------------------------------------------

WRITER = textwrap.dedent("""
    import sys
    from mgdata.mcap import McapWriter
    from mgdata.episode.synthetic import synthetic_episode
    from mgdata.zarr import ZarrWriter
    out = sys.argv[1]
    with McapWriter(out + "/log.mcap") as m, ZarrWriter(out + "/shard.zarr", image_size=(64, 64), block=8) as z:
        for i in range(100000):
            ep = synthetic_episode(i, seed=11, size=64)
            m.write(ep)
            z.append(ep)
            print(i, flush=True)
""")


def test_sigkill_mid_stream_keeps_every_committed_episode(tmp_path, python_child):
    proc = python_child("-c", WRITER, tmp_path, stdout=subprocess.PIPE, text=True)
    written = -1
    deadline = time.time() + 60
    while written < 45 and time.time() < deadline:
        written = int(proc.stdout.readline())
    assert sigkill(proc) == -signal.SIGKILL
    assert written >= 45
    with pytest.warns(UserWarning, match="truncated"):
        logged = list(read_mcap(tmp_path / "log.mcap"))
    assert len(logged) >= written + 1, "every episode written before the kill is in the MCAP log"
    shard = ZarrShard(str(tmp_path / "shard.zarr"))
    assert len(shard) % 8 == 0 and len(shard) >= (written + 1) // 8 * 8, "every committed block survives"
    for ep in logged:
        assert episodes_equal(ep, synthetic_episode(ep.episode_id, seed=11, size=64))
    for i in range(len(shard)):
        assert episodes_equal(shard.episode(i), synthetic_episode(i, seed=11, size=64))
    assert cli("validate", tmp_path / "shard.zarr", check=0).stdout.startswith("ok")
