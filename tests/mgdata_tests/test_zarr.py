"""Zarr shards: bit-exact round trips, resume, crash safety, refusal of bad stores, multi-shard datasets."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
import uuid
from pathlib import Path

import fsspec
import numpy as np
import pytest
import zarr

from mgdata.errors import DataError, VersionError
from mgdata.episode.records import episodes_equal
from mgdata.episode.schema import validate
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import COLUMNS, Dataset, ZarrShard, ZarrWriter, open_dataset

from helpers import sigkill, wait_for, write_shard

SIZE = 64  # small images keep the suite fast; the layout does not depend on the size


def episode(i: int, seed: int = 0, depth: bool = False):
    return synthetic_episode(i, seed=seed, size=SIZE, depth=depth)


def write(path, ids, block=8, depth=False, seed=0, **kw) -> list:
    return write_shard(path, [episode(i, seed, depth) for i in ids], SIZE, block, has_depth=depth, **kw)


def root_attrs(path) -> dict:
    return json.loads((Path(path) / "zarr.json").read_text())["attributes"]


def set_attrs(path, **changes) -> None:
    zarr.open_group(str(path), mode="r+").update_attributes(changes)


def one_line_error(exc_info) -> str:
    text = str(exc_info.value)
    assert "\n" not in text and text
    return text


@pytest.mark.parametrize("depth", [False, True])
def test_round_trip_is_bit_exact(tmp_path, depth):
    eps = [episode(i, depth=depth) for i in range(21)]  # two full blocks of 8 and a tail of 5
    if depth:
        eps[3].depth[0, :3] = [np.nan, -0.0, np.inf]  # bit patterns a lossy path would lose
    with ZarrWriter(tmp_path / "s.zarr", block=8, image_size=(SIZE, SIZE), has_depth=depth,
                    attrs={"object_set": "synthetic", "collector": {"rule": "cgs"}}) as w:
        for e in eps:
            w.append(e)
    shard = ZarrShard(tmp_path / "s.zarr")
    assert len(shard) == 21
    assert all(episodes_equal(shard.episode(i), e) for i, e in enumerate(eps))
    assert all(episodes_equal(a, b) for a, b in zip(shard.iter_episodes(), eps, strict=True))
    assert shard.episode(-1).episode_id == 20
    assert ("depth" in shard.fields) == depth
    attrs = shard.attrs
    validate("metagrasp.dataset", attrs)
    assert (attrs["count"], attrs["next_episode_id"], attrs["has_depth"]) == (21, 21, depth)
    assert (attrs["object_set"], attrs["collector"]) == ("synthetic", {"rule": "cgs"})
    assert set(attrs["arrays"]) == set(shard.fields)
    assert zarr.open_array(str(tmp_path / "s.zarr" / "pre_rgb"), mode="r").shape == (21, SIZE, SIZE, 3)
    with pytest.raises(IndexError, match=r"sample 21 is outside \[0, 21\)"):
        shard.episode(21)


def test_block_and_columns_match_the_episodes(tmp_path):
    eps = write(tmp_path / "s.zarr", range(20), block=8)
    shard = ZarrShard(tmp_path / "s.zarr")
    data = shard.block(5, 13)
    for name in ("pre_rgb", "pre_mask", "post_rgb", "post_mask"):
        np.testing.assert_array_equal(data[name], np.stack([getattr(e, name) for e in eps[5:13]]))
        assert data[name].dtype == getattr(eps[0], name).dtype
    assert [str(m) for m in data["meta"]] == [json.dumps(e.meta()) for e in eps[5:13]]
    np.testing.assert_array_equal(data["u"], [e.grasp.u for e in eps[5:13]])
    np.testing.assert_array_equal(data["angle"], [e.grasp.angle for e in eps[5:13]])
    np.testing.assert_array_equal(data["angle_index"], [e.grasp.angle_index for e in eps[5:13]])
    np.testing.assert_array_equal(shard.labels(), [e.label for e in eps])
    np.testing.assert_array_equal(shard.episode_ids(), np.arange(20))
    assert shard.object_ids() == [tuple(o.id for o in e.objects) for e in eps]
    assert shard.metas(18) == [e.meta() for e in eps[18:]]
    assert set(shard.block(0, 3, ["label"])) == {"label"}
    assert shard.block_size == 8
    with pytest.raises(IndexError, match=r"block \[15, 21\) is outside \[0, 20\)"):
        shard.block(15, 21)
    with pytest.raises(DataError, match="no array 'nope'"):
        shard.block(0, 2, ["nope"])
    with pytest.raises(DataError, match="'meta' is not a column"):
        shard.column("meta")


def test_resume_across_sessions_keeps_ids_continuous(tmp_path):
    path = tmp_path / "s.zarr"
    expected = []
    for session, n in enumerate((10, 7, 13, 1)):  # every session ends off a block boundary
        with ZarrWriter(path, block=8, image_size=(SIZE, SIZE)) as w:
            assert (w.count, w.next_episode_id) == (len(expected), len(expected))
            for _ in range(n):
                e = episode(w.next_episode_id, seed=session)
                w.append(e)
                expected.append(e)
        assert root_attrs(path)["count"] == len(expected)
    shard = ZarrShard(path)
    assert len(shard) == 31 and shard.attrs["next_episode_id"] == 31
    np.testing.assert_array_equal(shard.episode_ids(), np.arange(31))
    assert all(episodes_equal(shard.episode(i), e) for i, e in enumerate(expected))
    assert all(zarr.open_array(str(path / name), mode="r").shape[0] == 31 for name in shard.fields)


def test_ids_must_increase_and_gaps_carry_over(tmp_path):
    path = tmp_path / "s.zarr"
    write(path, [100, 105], block=4)
    with ZarrWriter(path, block=4, image_size=(SIZE, SIZE)) as w:
        assert w.next_episode_id == 106
        with pytest.raises(DataError, match="ids must increase"):
            w.append(episode(105))
        w.append(episode(200))
    assert ZarrShard(path).episode_ids().tolist() == [100, 105, 200]


def test_flush_commits_a_partial_block_that_readers_see(tmp_path):
    path = tmp_path / "s.zarr"
    eps = [episode(i) for i in range(12)]
    w = ZarrWriter(path, block=8, image_size=(SIZE, SIZE))
    for e in eps[:3]:
        w.append(e)
    assert len(ZarrShard(path)) == 0 and w.pending == 3  # buffered, not committed
    w.flush()
    assert len(ZarrShard(path)) == 3
    for e in eps[3:]:
        w.append(e)
    assert len(ZarrShard(path)) == 8  # the block end committed by itself
    w.close()
    shard = ZarrShard(path)
    assert len(shard) == 12 and all(episodes_equal(shard.episode(i), e) for i, e in enumerate(eps))
    with pytest.raises(DataError, match="the writer is closed"):
        w.append(episode(12))


def test_writer_copies_episodes_on_append(tmp_path):
    e = episode(0)
    want = e.pre_rgb.copy()
    with ZarrWriter(tmp_path / "s.zarr", block=8, image_size=(SIZE, SIZE)) as w:
        w.append(e)
        e.pre_rgb[:] = 0  # a collector reusing its render buffer
    np.testing.assert_array_equal(ZarrShard(tmp_path / "s.zarr").episode(0).pre_rgb, want)


def test_writer_refuses_mismatched_episodes_and_layouts(tmp_path):
    path = tmp_path / "s.zarr"
    with ZarrWriter(path, block=8, image_size=(SIZE, SIZE)) as w:
        with pytest.raises(DataError, match="image size") as e:
            w.append(synthetic_episode(0, size=32))
        one_line_error(e)
        with pytest.raises(DataError, match="depth"):
            w.append(episode(0, depth=True))
        with pytest.raises(DataError, match="expected an Episode, got str"):
            w.append("not an episode")
        w.append(episode(0))
    with pytest.raises(DataError, match="32x32"):
        ZarrWriter(path, image_size=(32, 32))
    with pytest.raises(DataError, match="depth"):
        ZarrWriter(path, image_size=(SIZE, SIZE), has_depth=True)
    with pytest.raises(DataError, match="count"):
        ZarrWriter(tmp_path / "t.zarr", attrs={"count": 5})
    with pytest.raises(DataError, match="object_set"):
        ZarrWriter(tmp_path / "u.zarr", attrs={"object_set": 7})
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not empty"):
        ZarrWriter(tmp_path / "junk")
    assert ZarrShard(path).episode_ids().tolist() == [0]


def test_resume_merges_new_free_form_attrs(tmp_path):
    path = tmp_path / "s.zarr"
    write(path, range(3), attrs={"object_set": "train-35"})
    with ZarrWriter(path, block=8, image_size=(SIZE, SIZE), attrs={"camera": {"fov_deg": 32}}):
        pass
    attrs = ZarrShard(path).attrs
    assert (attrs["object_set"], attrs["camera"], attrs["count"]) == ("train-35", {"fov_deg": 32}, 3)


def _die_at(monkeypatch, where: str, after: int) -> None:
    """Make the writer die on its (after+1)-th block: in the middle of the array writes or just before the commit."""
    calls = {"n": 0}
    if where == "data":
        real_set = zarr.Array.__setitem__

        def setitem(self, selection, value):
            if self.path == "post_rgb":
                calls["n"] += 1
                if calls["n"] > after:
                    raise KeyboardInterrupt("killed between two array writes")
            return real_set(self, selection, value)

        monkeypatch.setattr(zarr.Array, "__setitem__", setitem)
    else:
        real_update = zarr.Group.update_attributes

        def update(self, new):
            if "count" in new:
                calls["n"] += 1
                if calls["n"] > after:
                    raise KeyboardInterrupt("killed before the commit")
            return real_update(self, new)

        monkeypatch.setattr(zarr.Group, "update_attributes", update)


@pytest.mark.parametrize("where", ["data", "commit"])
def test_a_block_killed_before_its_commit_is_ignored_then_overwritten(tmp_path, monkeypatch, where):
    path = tmp_path / "s.zarr"
    _die_at(monkeypatch, where, after=2)
    w = ZarrWriter(path, block=4, image_size=(SIZE, SIZE))
    with pytest.raises(KeyboardInterrupt, match="killed"):
        for i in range(100):
            w.append(episode(i, seed=1))
    monkeypatch.undo()
    assert zarr.open_array(str(path / "pre_rgb"), mode="r").shape[0] >= 12  # part of block 3 is on disk
    shard = ZarrShard(path)
    assert len(shard) == 8 and shard.attrs["next_episode_id"] == 8
    assert all(episodes_equal(shard.episode(i), episode(i, seed=1)) for i in range(8))
    eps = write(path, range(8, 14), block=4, seed=2)  # resume writes over the uncommitted block
    shard = ZarrShard(path)
    want = [episode(i, seed=1) for i in range(8)] + eps
    assert len(shard) == 14 and all(episodes_equal(shard.episode(i), e) for i, e in enumerate(want))


_CHILD = """
import sys
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrWriter
path, block, size = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
w = ZarrWriter(path, block=block, image_size=(size, size))
i = w.next_episode_id
while True:
    w.append(synthetic_episode(i, seed=7, size=size))
    i += 1
"""


def _committed(path: Path) -> int:
    try:
        return root_attrs(path)["count"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0


def test_sigkilled_writer_leaves_a_readable_prefix_and_resumes(tmp_path, python_child):
    path, block = tmp_path / "s.zarr", 4
    child = python_child("-c", _CHILD, path, block, SIZE, stderr=subprocess.PIPE)
    wait_for(child, lambda: _committed(path) >= 5 * block, timeout=20, what="the child writer")
    time.sleep(np.random.default_rng().uniform(0, 0.05))  # land anywhere in the write loop
    assert sigkill(child) == -signal.SIGKILL
    shard = ZarrShard(path)
    n = len(shard)
    assert n >= 5 * block and n % block == 0  # only whole blocks were ever committed
    assert shard.attrs["next_episode_id"] == n
    np.testing.assert_array_equal(shard.episode_ids(), np.arange(n))
    assert all(episodes_equal(e, synthetic_episode(i, seed=7, size=SIZE)) for i, e in enumerate(shard.iter_episodes()))
    with ZarrWriter(path, block=block, image_size=(SIZE, SIZE)) as w:
        assert (w.count, w.next_episode_id) == (n, n)
        for i in range(n, n + 6):
            w.append(synthetic_episode(i, seed=7, size=SIZE))
    shard = ZarrShard(path)
    assert len(shard) == n + 6
    assert all(episodes_equal(e, synthetic_episode(i, seed=7, size=SIZE)) for i, e in enumerate(shard.iter_episodes()))
    assert not [p for p in path.rglob("*.partial")]  # temporary files of the killed write are gone


def test_resume_removes_temporary_files_of_a_killed_write(tmp_path):
    path = tmp_path / "s.zarr"
    write(path, range(5), block=4)
    leftover = path / "pre_rgb" / "c" / "1" / "0" / "0" / f"0.{uuid.uuid4().hex}.partial"
    leftover.parent.mkdir(parents=True, exist_ok=True)
    leftover.write_bytes(b"torn")
    keep = path / "README.partial"
    keep.write_text("not zarr's")
    with ZarrWriter(path, block=4, image_size=(SIZE, SIZE)):
        pass
    assert not leftover.exists() and keep.exists()
    assert len(ZarrShard(path)) == 5


def test_a_writer_killed_while_creating_leaves_an_empty_shard(tmp_path):
    path = tmp_path / "s.zarr"
    write(path, [], block=4)
    for name in ("post_rgb", "meta", "label"):  # as if killed before these arrays were made
        shutil.rmtree(path / name)
    shard = ZarrShard(path)
    assert len(shard) == 0 and shard.object_ids() == [] and len(shard.labels()) == 0
    assert shard.block(0, 0)["post_rgb"].shape == (0, SIZE, SIZE, 3)
    assert list(open_dataset([path]).iter_blocks()) == []
    eps = write(path, range(3), block=4)
    shard = ZarrShard(path)
    assert len(shard) == 3 and all(episodes_equal(shard.episode(i), e) for i, e in enumerate(eps))


@pytest.fixture
def shard_path(tmp_path):
    path = tmp_path / "s.zarr"
    write(path, range(10))
    return path


def test_missing_array_is_refused(shard_path):
    shutil.rmtree(shard_path / "post_mask")
    with pytest.raises(DataError, match="post_mask") as e:
        ZarrShard(shard_path)
    one_line_error(e)


def test_wrong_schema_name_is_refused(shard_path):
    set_attrs(shard_path, schema="metagrasp.grasp_episode")
    with pytest.raises(DataError, match="metagrasp.dataset") as e:
        ZarrShard(shard_path)
    one_line_error(e)


def test_newer_major_version_is_refused(shard_path):
    set_attrs(shard_path, schema_version="2.0")
    with pytest.raises(VersionError, match="newer") as e:
        ZarrShard(shard_path)
    one_line_error(e)
    with pytest.raises(VersionError, match="newer"):
        ZarrWriter(shard_path, image_size=(SIZE, SIZE))


def test_older_minor_version_names_migrate(shard_path):
    set_attrs(shard_path, schema_version="1.0")
    with pytest.raises(VersionError, match="metagrasp migrate"):
        ZarrShard(shard_path)


def test_bad_root_attrs_are_refused(shard_path):
    set_attrs(shard_path, count=-1)
    with pytest.raises(DataError, match="count"):
        ZarrShard(shard_path)
    set_attrs(shard_path, count=11)  # more than the arrays hold
    with pytest.raises(DataError, match="holds 10"):
        ZarrShard(shard_path)
    set_attrs(shard_path, count=10, kind="augmented")
    with pytest.raises(DataError, match="kind"):
        ZarrShard(shard_path)


NOT_A_SHARD = {"missing": "no Zarr store here", "garbage-files": "no Zarr store here",
               "garbage-json": "not a Zarr v3 group", "plain-zarr": "without metagrasp root attributes",
               "a-file": "no Zarr store here"}


@pytest.mark.parametrize("make", list(NOT_A_SHARD))
def test_not_a_shard_is_refused(tmp_path, make):
    path = tmp_path / "x"
    if make == "garbage-files":
        path.mkdir()
        (path / "data.bin").write_bytes(os.urandom(256))
    elif make == "garbage-json":
        path.mkdir()
        (path / "zarr.json").write_bytes(os.urandom(64))
    elif make == "plain-zarr":
        zarr.open_group(str(path), mode="w").create_array("a", shape=(3,), dtype="i4")
    elif make == "a-file":
        path.write_text("hello")
    with pytest.raises(DataError, match=NOT_A_SHARD[make]) as e:
        ZarrShard(path)
    one_line_error(e)


def test_dataset_over_local_and_url_shards(tmp_path):
    a, b, c = tmp_path / "a.zarr", tmp_path / "b.zarr", tmp_path / "c.zarr"
    url = f"memory://mg-test-{uuid.uuid4().hex}/d.zarr"
    parts = [write(a, range(0, 5)), write(b, range(5, 5)), write(c, range(100, 113)), write(url, range(200, 207))]
    try:
        want = [e for part in parts for e in part]
        ds = open_dataset([str(a), f"file://{b}", f"file://{c}", url])
        assert isinstance(ds, Dataset) and len(ds) == 25
        assert [ds.locate(i) for i in (0, 4, 5, 17, 18, 24, -1)] == [(0, 0), (0, 4), (2, 0), (2, 12), (3, 0),
                                                                      (3, 6), (3, 6)]
        assert all(episodes_equal(ds[i], e) for i, e in enumerate(want))
        assert all(episodes_equal(x, y) for x, y in zip(ds.iter_episodes(), want, strict=True))
        np.testing.assert_array_equal(ds.episode_ids(), [e.episode_id for e in want])
        np.testing.assert_array_equal(ds.labels(), [e.label for e in want])
        assert ds.object_ids() == [tuple(o.id for o in e.objects) for e in want]
        blocks = list(ds.iter_blocks(3, fields=["episode_id", "post_rgb"]))
        assert [len(x["episode_id"]) for x in blocks] == [3, 2, 3, 3, 3, 3, 1, 3, 3, 1]
        np.testing.assert_array_equal(np.concatenate([x["index"] for x in blocks]), np.arange(25))
        np.testing.assert_array_equal(np.concatenate([x["episode_id"] for x in blocks]), ds.episode_ids())
        np.testing.assert_array_equal(np.concatenate([x["post_rgb"] for x in blocks]),
                                      np.stack([e.post_rgb for e in want]))
        for i in (25, -26):
            with pytest.raises(IndexError, match=r"is outside \[0, 25\)"):
                ds[i]
    finally:
        fsspec.filesystem("memory").rm(url.split("://")[1].split("/")[0], recursive=True)


def test_dataset_refuses_mixed_layouts_and_bad_members(tmp_path):
    write(tmp_path / "a.zarr", range(2))
    write(tmp_path / "d.zarr", range(2), depth=True)
    with pytest.raises(DataError, match="mix"):
        open_dataset([tmp_path / "a.zarr", tmp_path / "d.zarr"])
    with pytest.raises(DataError, match="nowhere"):
        open_dataset([tmp_path / "a.zarr", tmp_path / "nowhere"])
    with pytest.raises(DataError, match="no shard paths given"):
        open_dataset([])


def test_columns_have_the_declared_dtypes(shard_path):
    shard = ZarrShard(shard_path)
    for name, dtype in COLUMNS.items():
        assert shard.column(name).dtype == np.dtype(dtype) and len(shard.column(name)) == 10
    assert shard.block(0, 1, ["pre_mask"])["pre_mask"].dtype == np.bool_
