"""A collection is always resumable: every state collect.json can be in, at any kill point of a first
run or of a resume (repeated), is valid, and a busy folder is refused as the lock, with its pid.

The default tier drives the real run record (:func:`run_collection` with real cut MCAP parts, the
real repair and manifest checks) and stands in for a SIGKILL with an exception raised where the
workers would run: nothing after that point is written, as after a kill. The slow test SIGKILLs
real collect commands, a first run and three resumes in a row, then resumes to the exact count.
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest

from mgdata.datasets.dataset import check_manifest, read_collection
from mgdata.files.lock import FolderLock, lock_owner
from mgdata.mcap import McapWriter, mcap_summary
from mgdata.episode.synthetic import synthetic_episode
from mgrobot.collect import COLLECT_FILE, CollectConfig, check_run, run_collection, stored_config, write_record
from mgrobot.collect.repair import logged_episodes

from helpers import cli, logged_count, sigkill, start_python, wait_for

SIZE = 32


class Killed(BaseException):
    """Stands for the SIGKILL of a collect while its workers run: nothing after it is written."""


def _killed(lock):
    raise Killed


def _cut_part(out: Path, name: str, first: int, n: int) -> None:
    """What a killed worker leaves: ``n`` complete episodes from id ``first``, no summary, no footer."""
    whole = out / "whole.tmp"
    w = McapWriter(whole)
    for i in range(first, first + n):
        w.write(synthetic_episode(i, size=SIZE))
    (out / name).write_bytes(whole.read_bytes())
    w.close()
    whole.unlink()


def _config(out: Path) -> CollectConfig:
    return CollectConfig(objects="blocks", samples=20, workers=1, image_size=SIZE, block=4, seed=0, out=str(out))


def test_a_resume_killed_three_times_leaves_a_valid_resumable_record(tmp_path):
    out = tmp_path / "c"
    config = _config(out)
    out.mkdir()
    write_record(config, [])  # what a first run records before its workers start
    done = 0
    for k, n in enumerate((3, 2, 4)):  # a kill cut part k; the next resume repairs it, and is killed in turn
        _cut_part(out, f"shard-000.part-{k:03d}.mcap", done, n)
        done += n
        with pytest.raises(Killed):
            run_collection(config, True, _killed, local=False)
        check_manifest(json.loads((out / COLLECT_FILE).read_text()), "collect.json")  # what validate and --resume check
        sessions = check_run(config, resume=True)
        assert len(sessions) == k + 1 and stored_config(out) == config
        line = sessions[-1]
        assert line["finished"] is False and line["episodes"] == done == logged_episodes(out)
        assert [r["action"] for r in line["repaired_logs"]] == ["rewritten closed"]
        assert not mcap_summary(out / f"shard-000.part-{k:03d}.mcap")["truncated"]


def test_a_record_left_by_the_earlier_repair_line_resumes(tmp_path):
    """The line an earlier metagrasp wrote before its workers started had no ``episodes``: it is mended on reading."""
    out = tmp_path / "c"
    config = _config(out)
    out.mkdir()
    _cut_part(out, "shard-000.part-000.mcap", 0, 3)
    write_record(config, [{"started": "2026-01-01T00:00:00+00:00", "repaired_logs": [], "finished": False}])
    sessions = check_run(config, resume=True)
    assert sessions[-1]["episodes"] == 3
    with pytest.raises(Killed):
        run_collection(config, True, _killed, local=False)
    check_manifest(json.loads((out / COLLECT_FILE).read_text()), "collect.json")
    assert [s["episodes"] for s in json.loads((out / COLLECT_FILE).read_text())["sessions"]] == [3, 3]


def test_a_busy_folder_is_refused_as_its_lock_even_where_its_record_does_not_pass(tmp_path):
    out = tmp_path / "c"
    config = _config(out)
    out.mkdir()
    write_record(config, [{"started": "2026-01-01T00:00:00+00:00"}])  # no episodes: fails the schema
    holder = start_python("-c", "import sys, time; from mgdata.files.lock import FolderLock; "
                          f"FolderLock({str(out)!r}).acquire(); print('held', flush=True); time.sleep(60)",
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        says = rf"{re.escape(str(out))}: another writer holds this folder \(pid {holder.pid} on "
        with pytest.raises(Exception, match=says):
            check_run(config, resume=True)
        proc = cli("collect", "--out", out, "--resume", timeout=120)
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert proc.returncode == 2 and len(lines) == 1 and re.search(says, lines[0]), proc.stderr
    finally:
        holder.kill()
        holder.wait(timeout=30)
    with pytest.raises(Exception, match=r"field sessions\.0: 'episodes' is a required property"):
        check_run(config, resume=True)  # free again: the record's own error
    assert (lock_owner(out) or {}).get("pid") == holder.pid, "the refusals left the lock file as its owner wrote it"
    FolderLock(out).acquire().release()


def _sessions(out: Path) -> list:
    try:
        return json.loads((out / COLLECT_FILE).read_text())["sessions"]
    except (OSError, ValueError, KeyError):
        return []


@pytest.mark.slow
@pytest.mark.sim
def test_sigkilled_resumes_three_times_in_a_row_then_resume_to_the_exact_count(tmp_path, python_child):
    n, workers = 24, 2
    out = tmp_path / "c"
    flags = ["--samples", n, "--workers", workers, "--image-size", 64, "--block", 4, "--seed", 5]

    def start(*more):
        return python_child("-m", "metagrasp.cli", "collect", "--out", out, *flags, *more, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)

    def kill(proc):
        sigkill(proc, group=True)  # the command and its workers: the kernel frees the folder's lock

    first = start()
    wait_for(first, lambda: logged_count(out) >= 3, timeout=180, what="the first collect")
    kill(first)
    # kill points of a resume: right after it took the folder, right after it recorded its repair, with workers busy
    points = [lambda p: (lock_owner(out) or {}).get("pid") == p.pid,
              lambda p: any(s.get("finished") is False for s in _sessions(out)[-1:]),
              lambda p: logged_count(out) >= before + 2]
    for k, reached in enumerate(points):
        before = logged_count(out)
        proc = start("--resume")
        wait_for(proc, lambda: reached(proc), timeout=180, what=f"resume {k + 1}")
        if k == 1:  # a second resume while this one holds the folder: the lock's refusal, naming its pid
            second = cli("collect", "--out", out, "--resume", timeout=120)
            assert second.returncode == 2 and f"another writer holds this folder (pid {proc.pid} on" in second.stderr
        kill(proc)
        check_manifest(json.loads((out / COLLECT_FILE).read_text()), f"collect.json after kill {k + 1}")
        assert stored_config(out) is not None and isinstance(check_run(stored_config(out), resume=True), list)
    done = cli("collect", "--out", out, "--resume", timeout=600)
    assert done.returncode == 0, done.stderr
    assert f"collected {n} episodes" in done.stdout
    read_collection(out)  # the manifest and the files it names agree
    check = cli("validate", out, timeout=300)
    assert check.returncode == 0 and "INVALID" not in check.stdout, check.stdout + check.stderr
    assert _sessions(out)[-1]["episodes"] == n
