"""A training run that fails before its first checkpoint leaves nothing it created; one that has a checkpoint
keeps it, to be resumed."""

from __future__ import annotations

import pytest

from helpers import digest, write_shard
from metagrasp.cli import main
from mgdata.episode.synthetic import synthetic_episode
from runs import FAST, SIZE, one_line

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def damaged_shard(tmp_path):
    """A shard whose pre_rgb chunk of episodes [8, 16) fails its checksum: found only when training reads it."""
    path = tmp_path / "damaged.zarr"
    write_shard(path, (synthetic_episode(i, seed=5, size=SIZE, traj_len=2) for i in range(24)), SIZE)
    chunk = path / "pre_rgb" / "c" / "1" / "0" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[10] ^= 0xFF
    chunk.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("existing", [False, True], ids=["new-folder", "existing-folder"])
def test_a_run_refusing_a_damaged_shard_leaves_nothing_it_created(existing, damaged_shard, tmp_path, capsys):
    out = tmp_path / "run"
    if existing:
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    before = digest(damaged_shard)
    assert main(["train", "--data", str(damaged_shard), "--out", str(out), "--epochs", "1", *FAST]) == 2
    assert "pre_rgb samples [8, 16) cannot be decoded" in one_line(capsys)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"] if existing else not out.exists()
    assert digest(damaged_shard) == before
