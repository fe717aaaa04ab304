"""The post view's depth (episode v1.5) through every file: a Zarr column and an MCAP topic of its own, read back
bit for bit, checked by validate like every image, and absent (said so) in an older shard after migration."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import zarr

from helpers import write_log, write_shard
from mgdata.episode.records import episodes_equal
from mgdata.errors import DataError
from mgdata.episode.synthetic import synthetic_episode
from mgdata.mcap import mcap_summary, read_mcap
from mgdata.migrate import migrate_path
from mgdata.verbs.validate import validate_path
from mgdata.zarr import ZarrShard

SIZE = 32


def _episodes(n: int = 6, depth: bool = True) -> list:
    return [synthetic_episode(i, seed=2, size=SIZE, depth=depth, traj_len=2) for i in range(n)]


def test_the_post_depth_has_a_column_and_a_topic_of_its_own(tmp_path):
    eps = _episodes()
    shard = str(tmp_path / "s.zarr")
    write_shard(shard, eps, SIZE, block=4, has_depth=True)
    z = ZarrShard(shard)
    assert "post_depth" in z.attrs["arrays"] and z.arrays["post_depth"].dtype == np.float32
    assert all(episodes_equal(a, b) for a, b in zip(eps, z.iter_episodes(), strict=True))
    log = write_log(tmp_path / "log.mcap", eps)
    topics = mcap_summary(log)["topics"]
    assert topics["/post/depth"]["messages"] == len(eps) and topics["/pre/depth"]["messages"] == len(eps)
    assert all(episodes_equal(a, b) for a, b in zip(eps, read_mcap(log), strict=True))
    assert validate_path(shard).ok and validate_path(str(log)).ok


def test_validate_finds_a_damaged_post_depth(tmp_path):
    shard = tmp_path / "s.zarr"
    write_shard(str(shard), _episodes(), SIZE, block=4, has_depth=True)
    chunk = sorted(p for p in (shard / "post_depth" / "c").rglob("*") if p.is_file())[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x80
    chunk.write_bytes(bytes(data))
    report = validate_path(str(shard))
    assert not report.ok and any(line.startswith("post_depth samples [0, 4)") for line in report.damaged), \
        report.line()
    assert not any(line.startswith("depth samples") for line in report.damaged)


def test_validate_finds_a_post_depth_the_record_does_not_promise(tmp_path):
    shard = tmp_path / "s.zarr"
    write_shard(str(shard), _episodes(), SIZE, block=4, has_depth=True)
    group = zarr.open_group(str(shard), mode="r+", zarr_format=3)
    docs = [json.loads(s) for s in group["meta"][:]]
    docs[1]["images"]["has_post_depth"] = False
    group["meta"][:] = np.array([json.dumps(d) for d in docs], dtype=object)
    report = validate_path(str(shard))
    assert not report.ok and any("#1: images.has_post_depth does not match" in line for line in report.bad), \
        report.line()


def test_a_v1_4_shard_with_depth_migrates_without_post_depth(tmp_path):
    """A shard as collected before 1.5: the pre-grasp depth only, its episodes at 1.4. Migration keeps every
    image and says the post view has no depth; it cannot make one."""
    shard = tmp_path / "old.zarr"
    eps = [synthetic_episode(i, seed=2, size=SIZE, depth=True, traj_len=2) for i in range(5)]
    eps = [dataclasses.replace(e, post_depth=None) for e in eps]
    write_shard(str(shard), eps, SIZE, block=4, has_depth=True, post_depth=False)
    group = zarr.open_group(str(shard), mode="r+", zarr_format=3)
    docs = [json.loads(s) for s in group["meta"][:]]
    for d in docs:
        del d["images"]["has_post_depth"]
        d["schema_version"] = "1.4"
    group["meta"][:] = np.array([json.dumps(d) for d in docs], dtype=object)
    assert "metagrasp migrate" in validate_path(str(shard)).line()
    lines = list(migrate_path(str(shard)))
    assert any("v1.4 → v1.5" in line and "has_post_depth" in line for line in lines), lines
    assert validate_path(str(shard)).ok
    back = list(ZarrShard(str(shard)).iter_episodes())
    assert all(b.post_depth is None and np.array_equal(b.depth, e.depth) for b, e in zip(back, eps, strict=True))
    assert all(episodes_equal(a, b) for a, b in zip(eps, back, strict=True))
    positive = next(b for b in back if b.label)
    with pytest.raises(DataError, match="without post_depth"):
        positive.sample_depth()
