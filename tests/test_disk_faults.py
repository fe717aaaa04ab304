"""A full disk and a read-only file system, for real: every verb that writes says so in one line and leaves
nothing half-written, and its inputs stay byte-identical.

The disks are a 192 KiB tmpfs and a read-only bind mount that each test mounts itself; where the kernel
refuses mounts (no root / CAP_SYS_ADMIN, e.g. an unprivileged container) the tests skip and say why.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from helpers import cli, digest, mounted_tmpfs, write_log, write_shard
from mgdata.episode.synthetic import synthetic_episode


def _mount(*argv) -> subprocess.CompletedProcess:
    return subprocess.run(["mount", *map(str, argv)], capture_output=True, text=True, timeout=30)


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=30)


@pytest.fixture
def full_disk(tmp_path):
    """A folder on a 192 KiB file system: far smaller than any output below."""
    yield from mounted_tmpfs(tmp_path / "small", "192k")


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
    assert list(full_disk.iterdir()) == []  # no run folder, no metrics.jsonl, no lock, no temporaries
    assert digest(inputs) == before


def test_a_rerun_recording_onto_a_full_disk_is_one_line(inputs, full_disk):
    before = digest(inputs)
    proc = cli("view", inputs / "data.zarr", "--save", full_disk / "view.rrd")
    _one_line_error(proc)
    assert list(full_disk.iterdir()) == []
    assert digest(inputs) == before


def test_replay_frames_onto_a_full_disk_is_one_line_and_leaves_no_picture(inputs, full_disk):
    before = digest(inputs)
    proc = cli("replay", inputs / "data.mcap", "--trials", "8", "--frames", full_disk / "frames")
    assert proc.stderr.startswith("warning: 7 object mesh(es)"), proc.stderr  # synthetic boxes: drawn as axes
    proc.stderr = proc.stderr.split("\n", 1)[1]
    _one_line_error(proc, "no space left")
    assert list(full_disk.iterdir()) == []  # eight pictures of ~38 kB: before, the first five stayed
    assert digest(inputs) == before


def test_a_trial_recording_onto_a_full_disk_leaves_no_temporary(full_disk):
    import errno

    import numpy as np

    from mgdata.episode.meshes import Mesh
    from mgrobot.evaluation import TrialRecorder

    episodes = [synthetic_episode(i, size=96, seed=i, realistic=True) for i in range(100)]  # ~500 kB
    tetrahedron = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]]), np.array([[0, 1, 2], [0, 1, 3]])
    with pytest.raises(OSError) as e:
        with TrialRecorder(full_disk / "trials.mcap") as recorder:
            recorder.meshes.update({o.mesh_hash: Mesh(o.mesh_hash, *tetrahedron) for e in episodes for o in e.objects})
            for ep in episodes:
                recorder.write(None, ep)
    assert e.value.errno == errno.ENOSPC
    assert list(full_disk.iterdir()) == []  # before, .trials.tmp-PID.mcap stayed


def _results():
    from mgrobot.evaluation.scenarios import Attempt, ScenarioConfig
    from mgrobot.evaluation.stats import EvalResult

    attempts = [Attempt(policy="random", scenario="singular", set="blocks", object_id=f"o{i % 4}", success=i % 3 == 0,
                        reason="ok" if i % 3 == 0 else "slipped", u=10, v=12, angle=0.0, angle_index=0, score=0.5,
                        texture="grey", round=i, lifted=None, width=0.03, plan_s=0.001, grasp_s=0.04)
                for i in range(40)]
    return [EvalResult("random", "singular", "blocks", ScenarioConfig(grasps=10), attempts, objects=4)]


def test_results_onto_a_nearly_full_disk_leave_neither_file(full_disk, tmp_path):
    """Room for results.json but not for the plot: before, results.json stayed without it."""
    import os

    from mgrobot.evaluation import write_results

    json_path, _ = write_results(_results(), tmp_path / "room")
    room = -(-json_path.stat().st_size // 4096) * 4096 + 4096
    filler = full_disk / "filler"
    free = os.statvfs(full_disk).f_bavail * os.statvfs(full_disk).f_frsize
    filler.write_bytes(b"\0" * (free - room))
    with pytest.raises(OSError):
        write_results(_results(), full_disk / "out")
    assert list(full_disk.iterdir()) == [filler]


@pytest.mark.slow
@pytest.mark.sim
def test_evaluate_recording_onto_a_full_disk_is_one_line_and_leaves_nothing(full_disk):
    """The whole verb: 64 recorded trials (~350 kB) on the 192 KiB disk."""
    proc = cli("evaluate", "--policy", "random", "--objects", "blocks", "--grasps", "8", "--image-size", "64",
               "--profile", "fast", "--record", full_disk / "trials.mcap")
    assert "Traceback" not in proc.stderr, proc.stderr
    proc.stderr = proc.stderr.strip().splitlines()[-1]  # after the progress lines
    _one_line_error(proc, "no space left")
    assert list(full_disk.iterdir()) == []
