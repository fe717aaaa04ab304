"""A full disk and a read-only file system, for real: every verb that writes says so in one line and leaves
nothing half-written, and its inputs stay byte-identical.

The disks are a 192 KiB tmpfs and a read-only bind mount that each test mounts itself; where the kernel
refuses mounts (no root / CAP_SYS_ADMIN, e.g. an unprivileged container) the tests skip and say why.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from helpers import cli, digest, write_log, write_shard
from mgdata.synthetic import synthetic_episode


def _mount(*argv) -> subprocess.CompletedProcess:
    return subprocess.run(["mount", *map(str, argv)], capture_output=True, text=True, timeout=30)


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=30)


@pytest.fixture
def full_disk(tmp_path):
    """A folder on a 192 KiB file system: far smaller than any output below."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    done = _mount("-t", "tmpfs", "-o", "size=192k", "tmpfs", mnt)
    if done.returncode:
        pytest.skip(f"this kernel refuses a tmpfs mount here ({done.stderr.strip()})")
    yield mnt
    _umount(mnt)


@pytest.fixture
def read_only(tmp_path):
    """A folder whose file system is mounted read-only."""
    src, mnt = tmp_path / "ro-src", tmp_path / "ro"
    src.mkdir()
    mnt.mkdir()
    done = _mount("--bind", src, mnt)
    if done.returncode:
        pytest.skip(f"this kernel refuses a bind mount here ({done.stderr.strip()})")
    again = _mount("-o", "remount,bind,ro", mnt)
    if again.returncode:
        _umount(mnt)
        pytest.skip(f"this kernel refuses a read-only remount here ({again.stderr.strip()})")
    yield mnt
    _umount(mnt)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    episodes = [synthetic_episode(i, size=64, seed=i, realistic=False) for i in range(24)]
    write_shard(d / "data.zarr", episodes)
    write_log(d / "data.mcap", episodes)
    return d


def _one_line_error(proc, *words):
    err = proc.stderr.strip()
    assert proc.returncode not in (0, 1), proc.stdout + proc.stderr
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert all(w in err for w in words), err


WRITES = {
    "convert to MCAP": lambda src, out: ("convert", src / "data.zarr", out / "copy.mcap"),
    "convert to Zarr": lambda src, out: ("convert", src / "data.mcap", out / "copy.zarr"),
    "augment": lambda src, out: ("augment", src / "data.zarr", out / "aug.zarr", "--workers", "1"),
    "contact sheet": lambda src, out: ("inspect", src / "data.zarr", "--grid", out / "grid.png", "-n", "24"),
    "migrate --out": lambda src, out: ("migrate", src / "data.mcap", "--out", out / "migrated.mcap"),
}


@pytest.mark.parametrize("verb", sorted(WRITES))
def test_a_full_disk_is_one_line_and_leaves_nothing(verb, inputs, full_disk):
    before = digest(inputs)
    proc = cli(*WRITES[verb](inputs, full_disk))
    if proc.returncode == 0:  # migrate of a current file only copies; a copy this small may fit
        assert verb == "migrate --out", proc.stdout + proc.stderr
        return
    _one_line_error(proc, "no space left")
    assert list(full_disk.iterdir()) == []
    assert digest(inputs) == before


@pytest.mark.parametrize("verb", sorted(WRITES))
def test_a_read_only_file_system_is_one_line_before_any_work(verb, inputs, read_only):
    before = digest(inputs)
    proc = cli(*WRITES[verb](inputs, read_only))
    _one_line_error(proc, str(read_only))
    assert "read-only" in proc.stderr or "not writable" in proc.stderr, proc.stderr
    assert digest(inputs) == before


def test_training_onto_a_full_disk_is_one_line(inputs, full_disk):
    before = digest(inputs)
    proc = cli("train", "--data", inputs / "data.zarr", "--out", full_disk / "run", "--steps", "2", "--batch", "2",
               "--workers", "0", "--eval-every", "2")
    _one_line_error(proc)
    assert "space" in proc.stderr or "full" in proc.stderr, proc.stderr
    leftovers = [p.name for p in full_disk.rglob("*") if p.is_file() and p.stat().st_size and "tmp" in p.name]
    assert leftovers == []
    assert digest(inputs) == before


def test_a_rerun_recording_onto_a_full_disk_is_one_line(inputs, full_disk):
    before = digest(inputs)
    proc = cli("view", inputs / "data.zarr", "--save", full_disk / "view.rrd")
    _one_line_error(proc)
    assert list(full_disk.iterdir()) == []
    assert digest(inputs) == before
