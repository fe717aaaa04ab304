"""mgrobot's verbs under faults, through the real CLI: outputs never clobber inputs, one writer per
collection, bounded requests, a resumed collection that validates clean, mesh checks that hold and
set names that stay apart. Each refusal is one line with exit 2, and the inputs are byte-identical
afterwards.

The simulating tests keep to a few episodes at small images; the rest stop before any simulator starts.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from metagrasp import cli as metagrasp_cli
from mgdata.errors import DataError
from mgdata.files.lock import LOCK_FILE, lock_owner
from mgdata.mcap import McapReader, McapWriter, mcap_summary, read_meshes
from mgdata.episode.meshes import Mesh, mesh_digest
from mgdata.episode.records import SceneObject
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrShard
from mgrobot.collect import CollectConfig, check_resources, repair_cut_logs
from mgrobot.collect import resources as resources_mod
from mgrobot.sim.objects import load_mesh, resolve_objects, resolve_sets

from helpers import cli, digest, logged_count, wait_for, write_log, write_shard

SIZE = 32


def snapshot(*paths: Path) -> dict:
    return {str(p): digest(p) for p in paths}


def one_line(proc: subprocess.CompletedProcess, code: int, pattern: str) -> str:
    """The single stderr line of a refused verb, matching ``pattern``."""
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert re.search(pattern, lines[0]), lines[0]
    return lines[0]


def main(argv: list[str], capsys) -> tuple[int, str]:
    """The real ``metagrasp`` entry point in this process: (exit code, the one stderr line)."""
    try:
        code = metagrasp_cli.main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) <= 1, err
    return code, err[0] if err else ""


def leftovers(folder: Path) -> list[str]:
    """Temporaries a write left behind in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name)


@pytest.fixture
def log(tmp_path) -> Path:
    return write_log(tmp_path / "x.mcap", [synthetic_episode(i, size=SIZE, shard="eval-x") for i in range(4)])


@pytest.fixture
def shard(tmp_path) -> Path:
    path = tmp_path / "base.zarr"
    write_shard(path, [synthetic_episode(i, size=SIZE) for i in range(6)], size=SIZE, block=4)
    return path


# --- view / replay --save and --frames ----------------------------------------------------------

@pytest.mark.parametrize("case, pattern", [
    ("itself", r"x\.mcap: is the input .*x\.mcap; choose another output"),
    ("victim", r"--save .*victim\.mcap: give a \.rrd file name"),
    ("existing", r"old\.rrd: exists; pass --force to replace it"),
    ("inside", r"base\.zarr/view\.rrd: is the input .*base\.zarr"),
    ("folder", r"d\.rrd: is a folder, the output is a file"),
    ("under-a-file", r"x\.mcap: is a file, so view\.rrd cannot be written inside it"),
])
def test_view_save_refuses_what_would_destroy_an_input_or_a_file(case, pattern, log, shard, tmp_path, capsys):
    victim = write_log(tmp_path / "victim.mcap", [synthetic_episode(9, size=SIZE)])
    (tmp_path / "old.rrd").write_bytes(b"an earlier recording")
    (tmp_path / "d.rrd").mkdir()
    save = {"itself": log, "victim": victim, "existing": tmp_path / "old.rrd", "inside": shard / "view.rrd",
            "folder": tmp_path / "d.rrd", "under-a-file": log / "view.rrd"}[case]
    before = snapshot(log, shard, victim, tmp_path / "old.rrd")
    code, line = main(["view", log, shard, "--save", save], capsys)
    assert code == 2 and re.search(pattern, line), line
    assert snapshot(log, shard, victim, tmp_path / "old.rrd") == before


def test_view_force_replaces_an_rrd_whole_and_makes_its_folder(log, tmp_path, capsys):
    from rerun.chunk import RrdReader

    old = tmp_path / "old.rrd"
    old.write_bytes(b"an earlier recording")
    assert main(["view", log, "--save", old, "--force"], capsys)[0] == 0
    assert sum(c.num_rows for c in RrdReader(str(old)).stream()) > 0
    new = tmp_path / "new" / "sub" / "v.rrd"
    assert main(["view", log, "--save", new], capsys)[0] == 0 and new.is_file()
    assert leftovers(tmp_path) == [] and leftovers(new.parent) == []


def _tmpfs(where: Path, options: str) -> Path:
    where.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True)
    if proc.returncode:
        why = proc.stderr.strip() or "not permitted"
        pytest.skip(f"cannot mount a tmpfs here ({why}): the kernel lets only root or CAP_SYS_ADMIN mount one")
    return where


@pytest.fixture
def small_disk(tmp_path):
    disk = _tmpfs(tmp_path / "small", "size=20k")
    yield disk
    subprocess.run(["umount", str(disk)], check=True)


@pytest.fixture
def read_only(tmp_path):
    disk = _tmpfs(tmp_path / "ro", "ro,size=1m")
    yield disk
    subprocess.run(["umount", str(disk)], check=True)


def test_view_save_on_a_full_disk_is_one_line_and_leaves_nothing(log, small_disk):
    """Rerun's own file writer can keep a truncated file or hang on a full disk; through its pipe it cannot."""
    before = digest(log)
    proc = cli("view", log, "--save", small_disk / "v.rrd", timeout=120)
    one_line(proc, 2, rf"{small_disk}/v\.rrd: no space left on the device")
    assert list(small_disk.iterdir()) == [] and digest(log) == before


def test_view_save_on_a_read_only_disk_is_refused_before_reading(log, read_only, capsys):
    code, line = main(["view", log, "--save", read_only / "v.rrd"], capsys)
    assert code == 2 and re.search(r"not writable \(read-only file system", line), line


@pytest.mark.parametrize("case, pattern", [
    ("itself", r"x\.mcap: is the input"),
    ("existing", r"old\.rrd: exists; pass --force"),
    ("frames-not-empty", r"frames: exists; pass --force"),
    ("frames-a-file", r"old\.rrd: exists and is a file, the output is a folder"),
    ("frames-inside-run", r"run/frames: is the input .*run"),
])
def test_replay_outputs_are_checked_before_anything_is_read(case, pattern, log, tmp_path, capsys):
    old = tmp_path / "old.rrd"
    old.write_bytes(b"an earlier recording")
    frames = tmp_path / "frames"
    frames.mkdir()
    (frames / "mine.png").write_bytes(b"not a replay")
    run = tmp_path / "run"
    run.mkdir()
    write_log(run / "t.mcap", [synthetic_episode(0, size=SIZE)])
    argv = {"itself": [log, "--save", log], "existing": [log, "--save", old],
            "frames-not-empty": [log, "--frames", frames], "frames-a-file": [log, "--frames", old],
            "frames-inside-run": [run, "--frames", run / "frames"]}[case]
    before = snapshot(log, old, frames, run)
    code, line = main(["replay", *argv], capsys)
    assert code == 2 and re.search(pattern, line), line
    assert snapshot(log, old, frames, run) == before


def test_replay_save_force_replaces_the_recording(log, tmp_path, capsys):
    old = tmp_path / "old.rrd"
    old.write_bytes(b"an earlier recording")
    assert main(["replay", log, "--save", old, "--force", "--trials", "2"], capsys)[0] == 0
    assert old.read_bytes() != b"an earlier recording" and leftovers(tmp_path) == []


# --- evaluate --out / --record ------------------------------------------------------------------

@pytest.mark.parametrize("case, pattern", [
    ("out-a-file", r"afile\.txt: exists and is a file, the output is a folder"),
    ("record-exists", r"old\.mcap: exists; pass --force to replace it"),
    ("record-is-out", r"--record .*: is the --out folder"),
    ("results-exist", r"results\.json: exists; pass --force"),
    ("out-in-meshes", r"meshes/o: is the input .*meshes; choose another output"),
])
def test_evaluate_outputs_fail_before_any_simulation(case, pattern, tmp_path, capsys):
    meshes = _mesh_folder(tmp_path / "meshes")
    (tmp_path / "afile.txt").write_text("notes\n")
    old = write_log(tmp_path / "old.mcap", [synthetic_episode(i, size=SIZE) for i in range(3)])
    done = tmp_path / "done"
    done.mkdir()
    (done / "results.json").write_text("{}\n")
    extra = {"out-a-file": ["--out", tmp_path / "afile.txt"], "record-exists": ["--record", old],
             "record-is-out": ["--out", tmp_path / "o", "--record", tmp_path / "o"],
             "results-exist": ["--out", done], "out-in-meshes": ["--out", meshes / "o"]}[case]
    before = snapshot(tmp_path / "afile.txt", old, done, meshes)
    started = time.perf_counter()
    code, line = main(["evaluate", "--policy", "random", "--objects", "blocks", meshes, *extra], capsys)
    assert code == 2 and re.search(pattern, line), line
    assert time.perf_counter() - started < 3.0, "the refusal came after work (no scene may be built)"
    assert snapshot(tmp_path / "afile.txt", old, done, meshes) == before


def _mesh_folder(folder: Path, size=(0.04, 0.05, 0.03)) -> Path:
    folder.mkdir(parents=True)
    trimesh.creation.box(size).export(folder / "box.obj")
    return folder


@pytest.mark.sim
def test_evaluate_record_folder_is_made_and_sets_of_one_name_stay_apart(tmp_path, capsys):
    """A mesh folder named like an embedded set is its own row, in the table, the plot and results.json;
    --record makes its folder; a second run is refused (its outputs exist) until --force."""
    own = _mesh_folder(tmp_path / "mine" / "blocks")
    record = tmp_path / "new" / "sub" / "trials.mcap"
    argv = ["evaluate", "--policy", "random", "--objects", "blocks", own, "--grasps", "1", "--image-size", "64",
            "--profile", "fast", "--out", tmp_path / "o", "--record", record]
    code = metagrasp_cli.main([str(a) for a in argv])
    out = capsys.readouterr().out
    assert code == 0, out
    rows = [line.split("|")[0].strip() for line in out.splitlines() if "|" in line][1:]
    assert rows == ["blocks", str(own)]
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert [(r["set"], r["success"]["attempts"]) for r in doc["results"]] == [("blocks", 8), (str(own), 1)]
    assert str(own) in doc["table"] and (tmp_path / "o" / "success_rate.png").is_file()
    assert McapReader(record).count() == 9 and leftovers(record.parent) == []
    shards = {e.shard for e in McapReader(record).episodes()}
    assert shards == {"eval-random-singular-blocks", f"eval-random-singular-{own}"}
    before = snapshot(record, tmp_path / "o")
    code, line = main(argv, capsys)
    assert code == 2 and re.search(r"results\.json: exists; pass --force", line), line
    assert snapshot(record, tmp_path / "o") == before


def test_set_labels_are_unique_in_a_run(tmp_path):
    a, b = _mesh_folder(tmp_path / "a" / "meshes"), _mesh_folder(tmp_path / "b" / "meshes")
    adv = _mesh_folder(tmp_path / "c" / "adversarial")
    alone = _mesh_folder(tmp_path / "d" / "cans")
    labels = [name for name, _ in resolve_sets(["adversarial", str(adv), str(a), str(b), str(alone), str(a) + "/"])]
    assert labels == ["adversarial", str(adv), str(a), str(b), "cans"]  # a folder given twice is one set
    assert resolve_objects(str(adv))[0] == str(adv)  # never reported under an embedded set's name
    assert {m.set for m in resolve_sets([str(a), str(b)])[1][1]} == {str(b)}


# --- collect: one writer, bounded requests, a resume that validates clean -------------------------

N, WORKERS, COLLECT_SIZE, BLOCK, SEED = 40, 2, 96, 4, 5  # 96², seed 5: the settings test_collect knows to work


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _holds(pid: int, path: Path) -> bool:
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            if os.readlink(fd) == str(path):
                return True
        except OSError:
            pass
    return False


@pytest.mark.sim
def test_second_writer_is_refused_and_a_killed_collection_resumes_to_a_clean_folder(tmp_path, python_child):
    out = tmp_path / "c"
    flags = ["--samples", N, "--workers", WORKERS, "--image-size", COLLECT_SIZE, "--block", BLOCK, "--seed", SEED]
    with open(tmp_path / "first.log", "w") as first_log:
        first = python_child("-m", "metagrasp.cli", "collect", "--out", out, *flags, stdout=first_log,
                             stderr=subprocess.STDOUT, start_new_session=True)
        wait_for(first, lambda: (lock_owner(out) or {}).get("pid") == first.pid and logged_count(out) >= 2 * WORKERS,
                 timeout=120, what="the first collect")
        os.killpg(first.pid, signal.SIGSTOP)  # held mid-collection, however fast this machine is
        workers = _children(first.pid)
        assert sum(_holds(w, out / LOCK_FILE) for w in workers) == WORKERS, "every worker holds the lock"
        second = cli("collect", "--out", out, "--resume", timeout=120)
        one_line(second, 2, rf"{out}: another writer holds this folder \(pid {first.pid} on .*collect --out {out}")
        os.kill(first.pid, signal.SIGKILL)  # the parent alone: its workers follow it, the kernel frees the lock
        first.wait(timeout=30)
        deadline = time.monotonic() + 15
        while any(Path(f"/proc/{w}").exists() for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
    cut = [p.name for p in sorted(out.glob("*.mcap")) if mcap_summary(p)["truncated"]]
    assert cut, "a kill mid-collection leaves its parts without a footer"

    done = cli("collect", "--out", out, "--resume", timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"collected {N} episodes" in done.stdout and "rewritten closed" in done.stdout
    record = json.loads((out / "collect.json").read_text())
    assert {r["part"] for r in record["sessions"][-1]["repaired_logs"]} == set(cut)
    for part in cut:  # a repaired part still carries the meshes of the episodes it kept
        named = {o.mesh_hash for e in McapReader(out / part).episodes() for o in e.objects}
        carried = read_meshes(out / part)
        assert carried.declared and named <= set(carried.meshes), part
    paths = sorted(out.glob("shard-*"))
    proc = cli("validate", *paths, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert all(line.startswith("ok ") for line in proc.stdout.splitlines()), proc.stdout
    shard_ids = [i for p in sorted(out.glob("*.zarr")) for i in ZarrShard(p).episode_ids().tolist()]
    log_ids = [e.episode_id for p in sorted(out.glob("*.mcap")) for e in McapReader(p).episodes()]
    assert sorted(shard_ids) == list(range(N)) and sorted(log_ids) == list(range(N))  # each id once


def test_a_repaired_part_keeps_the_mesh_attachments_of_its_complete_episodes(tmp_path):
    v = np.array([[x, y, z] for x in (-.02, .02) for y in (-.03, .03) for z in (0, .04)], np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5]], np.int32)
    box = Mesh(mesh_digest(v, f), v, f, 1.0, (0.9, 0.3, 0.1, 1.0), "procedural:box")
    whole, part = tmp_path / "whole.mcap", tmp_path / "shard-000.part-000.mcap"
    w = McapWriter(whole, meshes={box.key: box})
    for i in range(2):
        ep = synthetic_episode(i, size=SIZE)
        w.write(dataclasses.replace(ep, objects=[SceneObject("box", "folder", box.key, 1.0, ep.objects[0].pose)]))
    part.write_bytes(whole.read_bytes())  # what a killed worker leaves: its chunks, no footer
    w.close()
    assert [r["action"] for r in repair_cut_logs(tmp_path)] == ["rewritten closed"]
    carried = read_meshes(part)
    assert not mcap_summary(part)["truncated"] and carried.declared and set(carried.meshes) == {box.key}
    assert np.array_equal(carried.meshes[box.key].vertices, v)
    assert cli("validate", part, check=0).stdout.startswith(f"ok {part}: mcap, 2 episodes")


def test_workers_past_the_machine_are_refused_before_a_process_starts(tmp_path, capsys):
    out = tmp_path / "c"
    started = time.perf_counter()
    code, line = main(["collect", "--out", out, "--workers", 100000, "--samples", 100000], capsys)
    assert code == 2 and re.search(r"^metagrasp collect: error: --workers: 100000 is more than 4 per CPU "
                                   r"\(\d+ CPUs here: at most \d+\)", line), line
    assert time.perf_counter() - started < 3.0 and not out.exists()


def test_workers_are_bounded_by_memory_and_samples_by_disk(tmp_path, monkeypatch):
    config = CollectConfig(samples=100, workers=4, out=str(tmp_path / "c"))
    monkeypatch.setattr(resources_mod, "cpu_count", lambda: 1)  # 4 workers per CPU: 4 at most
    monkeypatch.setattr(resources_mod, "available_memory", lambda: 1 * 2**30)  # 1 GiB: two workers at 224²
    with pytest.raises(DataError, match=r"^workers: 4 workers need ≈ 1\.5 GB .* at most 2 fit$"):
        check_resources(config)
    monkeypatch.setattr(resources_mod, "available_memory", lambda: 64 * 2**30)
    assert check_resources(config) == []
    eight = CollectConfig(samples=100, workers=8, out=str(tmp_path / "c"))
    with pytest.raises(DataError, match=r"^workers: 8 is more than 4 per CPU \(1 CPUs here: at most 4\)"):
        check_resources(eight)
    notes = check_resources(eight, resume=True)  # the collection's own count: slow, not refused
    assert [n.split(":")[0] for n in notes] == ["--workers"] and "it will run, slowly" in notes[0]
    too_many = r"^samples: 1000000000 episodes at 224² need ≈ 783\.6 TB more on disk.*realistic sensor"
    with pytest.raises(DataError, match=too_many):
        check_resources(CollectConfig(samples=10**9, out=str(tmp_path / "c")))
    room = resources_mod.episode_bytes(224) * 150  # 100 episodes fit, but take two thirds of the room
    monkeypatch.setattr(resources_mod.shutil, "disk_usage", lambda path: SimpleNamespace(free=room))
    notes = check_resources(config)
    assert len(notes) == 1 and notes[0].startswith("--samples: the collection will take ≈ 78.4 MB of the 117.5 MB free")


def test_absurd_samples_are_refused_with_the_estimate(tmp_path, capsys):
    code, line = main(["collect", "--out", tmp_path / "c", "--samples", 10**12], capsys)
    assert code == 2 and re.search(r"--samples: 1000000000000 episodes at 224² need ≈ [\d.]+ PB more on disk, "
                                   r"[\d.]+ [kMGT]?B is free", line), line
    assert not (tmp_path / "c").exists()


# --- mesh checks ----------------------------------------------------------------------------------

NAN_OBJ = "v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nv 0 0 0.05\nv nan 0 0\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\nf 1 2 5\n"


def test_a_nan_vertex_is_found_before_trimesh_drops_it(tmp_path, capsys):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "nan.obj").write_text(NAN_OBJ)
    assert len(trimesh.load(meshes / "nan.obj", force="mesh").vertices) == 4  # what trimesh alone would keep
    with pytest.raises(DataError, match=r"nan\.obj: 1 of 5 vertices are NaN or inf \(the first is vertex 5\)"):
        load_mesh(meshes / "nan.obj")
    before = digest(meshes)
    code, line = main(["collect", "--out", tmp_path / "c", "--objects", meshes, "--samples", 2], capsys)
    assert code == 2 and re.search(r"meshes/nan\.obj: 1 of 5 vertices are NaN or inf", line), line
    assert digest(meshes) == before and not (tmp_path / "c").exists()


def test_units_auto_reads_metres_and_millimetres_and_refuses_between(tmp_path, capsys):
    metres = _mesh_folder(tmp_path / "metres")
    mm = _mesh_folder(tmp_path / "mm", size=(40.0, 50.0, 30.0))
    ten = _mesh_folder(tmp_path / "ten", size=(10.0, 6.0, 4.0))  # 10 cm in centimetres? 10 mm? 10 m?
    assert resolve_objects(str(metres))[1][0].scale == 1.0
    with pytest.warns(UserWarning, match=r"box\.obj: 50 units across, read as millimetres \(--units auto\)"):
        assert np.allclose(sorted(resolve_objects(str(mm))[1][0].extents), [0.03, 0.04, 0.05], atol=1e-6)
    assert resolve_objects(str(mm), units="mm")[1][0].scale == 0.001
    code, line = main(["collect", "--out", tmp_path / "c", "--objects", ten, "--samples", 2], capsys)
    assert code == 2 and re.search(r"box\.obj: 10 units across, which --units auto does not guess .*"
                                   r"pass --units m or --units mm", line), line
    code, line = main(["collect", "--out", tmp_path / "c", "--objects", ten, "--samples", 2, "--units", "m"], capsys)
    assert code == 2 and re.search(r"10\.00 m across: too large .*pass --units mm\)", line), line
    assert np.isclose(resolve_objects(str(ten), units="mm")[1][0].extents.max(), 0.01)
    code, line = main(["evaluate", "--policy", "random", "--objects", ten, "--units", "cm"], capsys)
    assert code == 2 and "--units" in line and "invalid choice" in line
    assert not (tmp_path / "c").exists()


def test_units_are_part_of_the_collection_and_kept_on_resume():
    config = CollectConfig(units="mm", out="x")
    assert CollectConfig.from_dict(config.to_dict()).units == "mm" and "units" in config.settings()
    with pytest.raises(DataError, match="units: 'cm' is not one of auto, m, mm"):
        CollectConfig(units="cm")
