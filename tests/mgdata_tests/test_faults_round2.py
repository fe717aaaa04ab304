"""Faults of the data layer that used to pass unnoticed or as noise, each injected into real files and run
through the real CLI: a chunk its shard file's index marks absent, the asyncio noise after a checksum error,
a full disk under migrate, and migrate of a cut log that is already current."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import google_crc32c
import numpy as np
import pytest

from helpers import REPO, cli, digest, mounted_tmpfs, write_log, write_shard
from mgdata.augment import read_training
from mgdata.errors import DataError
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrShard

N, BLOCK, SIZE = 20, 8, 64  # pre_rgb/c/1/0/0/0 holds samples [8, 16)
ABSENT = 2**64 - 1  # zarr's shard index entry for a chunk that is not stored


def one_line(proc: subprocess.CompletedProcess, code: int, pattern: str, stream: str = "stderr") -> str:
    text = getattr(proc, stream)
    assert proc.returncode == code, proc.stdout + proc.stderr
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    assert re.search(pattern, lines[0]), lines[0]
    return lines[0]


def mark_absent(shard_file: Path, inner: int, per_shard: int = BLOCK) -> None:
    """Set one entry of a shard file's index (at its end: offset, length per inner chunk, then a crc32c) to
    "not stored", with a valid crc32c: the file stays present and its index intact."""
    data = bytearray(shard_file.read_bytes())
    size = 16 * per_shard + 4
    index = np.frombuffer(bytes(data[-size:-4]), "<u8").reshape(per_shard, 2).copy()
    assert (index[inner] != ABSENT).all()
    index[inner] = ABSENT
    raw = index.tobytes()
    data[-size:] = raw + google_crc32c.value(raw).to_bytes(4, "little")
    shard_file.write_bytes(bytes(data))


@pytest.fixture
def shard(tmp_path) -> Path:
    path = tmp_path / "a.zarr"
    write_shard(path, [synthetic_episode(i, seed=4, size=SIZE) for i in range(N)], size=SIZE, block=BLOCK)
    return path


# --- a chunk marked absent inside a present shard file ------------------------------------------

def test_an_absent_inner_chunk_is_invalid_and_every_reader_refuses_it(shard, tmp_path):
    """Before: validate said ok and convert, export and training read sample 10's pre_rgb as zeros."""
    assert cli("validate", shard).returncode == 0
    mark_absent(shard / "pre_rgb" / "c" / "1" / "0" / "0" / "0", inner=2)
    before = digest(shard)
    line = one_line(cli("validate", shard), 1, r"damaged: pre_rgb samples \[10, 11\) missing \(chunk marked absent "
                                               r"in its shard file's index\)", "stdout")
    assert line.startswith(f"INVALID {shard}: zarr, {N} episodes")
    refused = r"pre_rgb samples \[10, 11\) are missing from the store \(marked absent in its shard file's index\)"
    one_line(cli("convert", shard, tmp_path / "out.mcap"), 2, refused)
    one_line(cli("export", "lerobot", shard, tmp_path / "le"), 2, refused)
    assert not list(tmp_path.glob("*out*")) and not list(tmp_path.glob("*le*"))
    reader = ZarrShard(shard)
    with pytest.raises(DataError, match=refused):
        read_training(reader, 8, 16, np.zeros(8, np.uint8))  # the training loader's read of a block of failures
    with pytest.raises(DataError, match=refused):
        reader.episode(10)
    assert reader.episode(9).episode_id == 9 and reader.episode(11).episode_id == 11  # its neighbours read
    assert len(reader.block(16, N)["pre_rgb"]) == N - 16
    assert digest(shard) == before


def test_a_damaged_shard_index_is_invalid_for_its_samples_only(shard, tmp_path):
    f = shard / "post_mask" / "c" / "2" / "0" / "0"  # samples [16, 20)
    data = bytearray(f.read_bytes())
    data[-10] ^= 0x01  # inside the index, its crc32c left as it was
    f.write_bytes(bytes(data))
    one_line(cli("validate", shard), 1, r"damaged: post_mask samples \[16, 20\) cannot be decoded", "stdout")
    one_line(cli("convert", shard, tmp_path / "out.zarr"), 2, r"post_mask samples \[16, 20\) cannot be decoded")
    assert len(ZarrShard(shard).block(0, 16)["post_mask"]) == 16


# --- one line after a checksum error, not ~150 of asyncio noise ----------------------------------

def test_a_checksum_error_is_one_line_on_every_reading_verb(tmp_path):
    """A shard file of 64 chunks: zarr queues more chunk reads than it runs at once, and before, those left
    queued by the failed read printed "Exception ignored … Event loop is closed" at exit."""
    path = tmp_path / "a.zarr"
    write_shard(path, [synthetic_episode(i, seed=i, size=32) for i in range(64)], size=32, block=64)
    f = path / "pre_rgb" / "c" / "0" / "0" / "0" / "0"
    data = bytearray(f.read_bytes())
    data[10] ^= 0xFF
    f.write_bytes(bytes(data))
    for verb in (("convert", path, tmp_path / "o.mcap"), ("inspect", path, "--grid", tmp_path / "g.png"),
                 ("export", "lerobot", path, tmp_path / "le")):
        one_line(cli(*verb), 2, r"pre_rgb samples \[0, 64\) cannot be decoded .*checksum")


# --- migrate ------------------------------------------------------------------------------------

@pytest.fixture
def full_disk(tmp_path):
    """A 256 KiB tmpfs (mounted here; skipped where the kernel refuses)."""
    yield from mounted_tmpfs(tmp_path / "small", "256k")


def _fill(folder: Path) -> None:
    """Take every free byte of ``folder``'s file system."""
    with open(folder / "filler", "wb", buffering=0) as f:
        try:
            while f.write(b"\0" * 4096):
                pass
        except OSError:
            pass


def test_migrate_on_a_full_disk_names_the_cause(full_disk):
    """Before: `migrate: error: Error` (shutil.copytree's error carries no errno or strerror)."""
    old = full_disk / "old.zarr"
    shutil.copytree(REPO / "tests" / "fixtures" / "v1_0" / "episodes.zarr", old)
    _fill(full_disk)
    before = digest(old)
    for extra in ((), ("--out", full_disk / "new.zarr")):
        proc = cli("migrate", old, *extra)
        line = one_line(proc, 2, r"^metagrasp migrate: error: .*: no space left on the device")
        assert not line.endswith("Error") and "Traceback" not in proc.stderr
        assert sorted(p.name for p in full_disk.iterdir()) == ["filler", "old.zarr"]  # no temporary left
        assert digest(old) == before


def test_migrate_of_a_cut_current_log_names_the_truncation(tmp_path):
    """Before: "already at … v1.3, nothing to do", exit 0, for a log without its footer."""
    log = write_log(tmp_path / "cut.mcap", [synthetic_episode(i, size=32) for i in range(6)])
    os.truncate(log, int(os.path.getsize(log) * 0.7))
    before = digest(log)
    one_line(cli("migrate", log), 2, rf"{log}: truncated MCAP \(no footer\); recover it with `metagrasp migrate "
                                     rf"{log} --out NEW.mcap`")
    line = one_line(cli("migrate", log, "--dry-run"), 0, r"already at .* but truncated MCAP", "stdout")
    assert "nothing to do" not in line
    assert digest(log) == before
    proc = cli("migrate", log, "--out", tmp_path / "fixed.mcap", check=0)
    assert "recovered" in proc.stdout
    assert cli("validate", tmp_path / "fixed.mcap").returncode == 0
