"""``metagrasp collect --engine ray``: real Ray (a local runtime, and a two-node cluster on this machine), real SAPIEN.

The fast test runs a few episodes on a local runtime; the slow one starts a head node and a
second node with ``ray start`` (token authentication on, bound to 127.0.0.1, temporary files in
a folder of its own), SIGKILLs one worker task's process mid-range and checks the retried run
against a local ``--workers 2`` run of the same seed. Teardown kills that cluster's processes by
pid, never ``ray stop`` (which would stop every Ray runtime on the machine).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.sim

from mgdata.episode.records import IMAGE_FIELDS  # noqa: E402
from mgdata.verbs.validate import validate_path  # noqa: E402
from mgdata.zarr import COLUMNS, ZarrShard  # noqa: E402
from mgrobot.collect import COLLECT_FILE  # noqa: E402
from mgrobot.collect.engine_ray import TASK_NAME  # noqa: E402

from helpers import cli, free_port, python_env, run_python, start_python  # noqa: E402

SIZE, BLOCK, SEED = 96, 8, 3


def flags(out: Path, samples: int, *more: str) -> list[str]:
    return ["collect", "--out", str(out), "--samples", str(samples), "--workers", "2", "--image-size", str(SIZE),
            "--block", str(BLOCK), "--seed", str(SEED), *more]


def check_exact(out: Path, samples: int) -> list[ZarrShard]:
    """Every file valid (as ``metagrasp validate`` checks it); the shards hold ids 0..samples-1 once each, in order."""
    for path in [*sorted(out.glob("*.zarr")), *sorted(out.glob("*.mcap"))]:
        report = validate_path(str(path))
        assert report.ok, report.line()
    shards = [ZarrShard(out / f"shard-{w:03d}.zarr") for w in range(2)]
    ids = np.concatenate([s.episode_ids() for s in shards]).tolist()
    assert ids == list(range(samples))
    return shards


def session(out: Path) -> dict:
    return json.loads((out / COLLECT_FILE).read_text())["sessions"][-1]


def test_without_ray_the_error_names_the_extra(tmp_path):
    code = ("import sys; sys.modules['ray'] = None\n"  # what `import ray` meets where the package is not installed
            "from metagrasp.cli import main\n"
            f"sys.exit(main({flags(tmp_path / 'c', 4, '--engine', 'ray')!r}))")
    proc = run_python("-c", code, check=2)
    assert proc.stderr.strip().splitlines() == [
        "metagrasp collect: error: --engine ray needs the ray package, which is not installed: "
        "pip install 'metagrasp[ray]'"]
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("more,says", [
    (["--engine", "ray", "--address", "nohost"], "--address nohost: give auto or HOST:PORT"),
    (["--engine", "ray", "--address", "127.0.0.1:0"], "--address 127.0.0.1:0: give auto or HOST:PORT"),
    (["--address", "127.0.0.1:6379"], "--address: only with --engine ray"),
    (["--engine", "ray", "--address", "127.0.0.1:1"], "--address 127.0.0.1:1: no Ray head node answers there"),
])
def test_bad_address_is_one_line(tmp_path, more, says):
    pytest.importorskip("ray")
    proc = cli(*flags(tmp_path / "c", 4, *more), check=2)
    assert len(proc.stderr.strip().splitlines()) == 1 and says in proc.stderr, proc.stderr
    assert not (tmp_path / "c").exists()


def test_ray_engine_collects_on_a_local_runtime(tmp_path):
    """The default suite's real path: a local Ray runtime started for the run, two tasks, exact valid shards."""
    pytest.importorskip("ray")
    out = tmp_path / "c"
    proc = cli(*flags(out, 4, "--engine", "ray"), check=0)
    assert "collected 4 episodes" in proc.stdout
    check_exact(out, 4)
    assert session(out) | {"engine": "ray", "nodes": 1, "retried": {}, "episodes": 4, "collected": 4} == session(out)


# -- a two-node cluster, one task killed ------------------------------------------------------------------------------

def _cluster_processes(root: str) -> list:
    """Every process of the cluster whose files are under ``root``: the daemons naming it and their children."""
    import psutil

    found = {}
    for p in psutil.process_iter(["cmdline"]):
        try:
            if any(root in arg for arg in p.info["cmdline"] or ()):
                for q in (p, *p.children(recursive=True)):
                    found[q.pid] = q
        except psutil.Error:
            continue
    return list(found.values())


@pytest.fixture
def cluster(monkeypatch):
    """A head node and a second node, one CPU each, on 127.0.0.1 with token authentication (this test's own token,
    in the environment its children inherit); yields (address, the folder of its files)."""
    pytest.importorskip("ray")
    psutil = pytest.importorskip("psutil")
    root = tempfile.mkdtemp(prefix="mgray-", dir="/tmp")  # Ray's unix socket paths must stay under 107 bytes
    token = Path(root) / "token"
    token.write_text(secrets.token_hex(32))
    for name, value in (("RAY_AUTH_MODE", "token"), ("RAY_AUTH_TOKEN_PATH", str(token)),
                        ("RAY_USAGE_STATS_ENABLED", "0")):
        monkeypatch.setenv(name, value)
    ray_cli = str(Path(sys.executable).parent / "ray")
    address = f"127.0.0.1:{free_port()}"
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--temp-dir", f"{root}/r", "--disable-usage-stats"]
    try:
        for argv in ([ray_cli, "start", "--head", "--port", address.split(":")[1], "--include-dashboard", "false"],
                     [ray_cli, "start", "--address", address]):
            proc = subprocess.run([*argv, *common], env=python_env(), capture_output=True, text=True, timeout=120)
            assert proc.returncode == 0, proc.stdout + proc.stderr
        yield address, root
    finally:
        procs = _cluster_processes(root)
        for p in procs:
            try:
                p.kill()
            except psutil.Error:
                pass
        psutil.wait_procs(procs, timeout=30)
        shutil.rmtree(root, ignore_errors=True)


def _task_process(root: str, worker: int):
    """The process running worker ``worker``'s collect task on this cluster (titled ``ray::metagrasp-collect-WWW``)."""
    import psutil

    for p in _cluster_processes(root):
        try:
            if (p.cmdline() or [""])[0] == f"ray::{TASK_NAME}-{worker:03d}":
                return p
        except psutil.Error:
            continue
    return None


@pytest.mark.slow
def test_killed_task_on_a_two_node_cluster_gives_the_local_pools_dataset(tmp_path, cluster):
    """64 episodes on two nodes, one task SIGKILLed mid-range: retried, exact, valid, and equal to ``--workers 2``.

    Identical bit for bit: every image and mask, the Zarr columns (ids, labels, pixel, angle) and
    each episode's grasp, scene and camera. The trajectories of the killed worker's episodes from
    its resume point on are left out: a fresh scene gives them PhysX float noise (micrometres,
    mgrobot.collect.worker); the other worker's trajectories are identical too. ``stamp_ns``
    (wall clock) differs by design.
    """
    address, root = cluster
    n = 64
    out, ref = tmp_path / "ray", tmp_path / "local"
    child = start_python("-m", "metagrasp.cli", *flags(out, n, "--engine", "ray", "--address", address),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while min(_logged(out, w) for w in (0, 1)) < 5:  # both tasks well into their ranges of 32
            assert child.poll() is None, child.stderr.read()[-2000:]
            assert time.monotonic() < deadline, "the Ray run's workers logged no 5 episodes each in 240 s"
            time.sleep(0.05)
        killed_worker = 0
        victim = _task_process(root, killed_worker)
        assert victim is not None, "worker 0's collect task is not running"
        os.kill(victim.pid, signal.SIGKILL)
        stdout, stderr = child.communicate(timeout=300)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == 0, stderr[-2000:]
    assert f"collected {n} episodes" in stdout
    line = session(out)
    assert line["retried"] == {str(killed_worker): 1} and line["nodes"] == 2, line
    assert line["episodes"] == n and line["repaired_logs"], line  # the killed attempt's cut part, closed by the retry
    shards = check_exact(out, n)

    cli(*flags(ref, n), check=0, timeout=300)
    local = check_exact(ref, n)
    for w, (a, b) in enumerate(zip(shards, local)):
        for name in COLUMNS:
            assert np.array_equal(a.column(name), b.column(name)), (w, name)
        resumed_at = _resume_point(out, w) if w == killed_worker else len(a)
        for x, y in zip(a.iter_episodes(), b.iter_episodes(), strict=True):
            for field in IMAGE_FIELDS:
                assert np.array_equal(getattr(x, field), getattr(y, field)), (x.episode_id, field)
            mx, my = x.meta(), y.meta()
            for key in ("stamp_ns", *(("trajectory",) if x.episode_id - a.episode_ids()[0] >= resumed_at else ())):
                mx.pop(key), my.pop(key)
            assert mx == my, x.episode_id

    proc = cli("collect", "--out", str(out), "--resume", "--engine", "ray", "--address", address, check=0)
    assert "0 new" in proc.stdout
    check_exact(out, n)
    assert [s.get("engine") for s in json.loads((out / COLLECT_FILE).read_text())["sessions"]] == ["ray", "ray"]


def _logged(out: Path, worker: int) -> int:
    """Episodes worker ``worker``'s MCAP parts hold right now (while it may be writing them)."""
    from mgdata.mcap import mcap_summary

    total = 0
    for part in out.glob(f"shard-{worker:03d}.part-*.mcap"):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # an open part has no summary yet
                total += mcap_summary(part)["episodes"]
        except Exception:  # caught mid-write: look again next time
            pass
    return total


def _resume_point(out: Path, worker: int) -> int:
    """How many episodes of ``worker`` the killed attempt left (its first, repaired MCAP part holds them)."""
    from mgdata.mcap import mcap_summary

    first = sorted(out.glob(f"shard-{worker:03d}.part-*.mcap"))[0]
    return mcap_summary(first)["episodes"]


# -- evaluate ---------------------------------------------------------------------------------------------------------

def _without_timing(x):
    if isinstance(x, dict):
        return {k: _without_timing(v) for k, v in x.items() if k != "timing" and not k.endswith("_s")}
    if isinstance(x, list):
        return [_without_timing(v) for v in x]
    return x


@pytest.mark.slow
def test_evaluate_on_ray_gives_the_local_results(tmp_path):
    """Every scenario × set × policy run a Ray task: every attempt (object, pixel, angle, outcome, reason) and every
    rate the same as in one local process; only the timings differ."""
    pytest.importorskip("ray")
    base = ["evaluate", "--policy", "random", "antipodal", "--scenario", "singular", "isolated", "--objects", "blocks",
            "--grasps", "2", "--rounds", "1", "--image-size", str(SIZE), "--profile", "fast", "--seed", "4"]
    docs = {}
    for engine in ("local", "ray"):
        proc = cli(*base, "--engine", engine, "--out", str(tmp_path / engine), check=0, timeout=600)
        assert "blocks" in proc.stdout
        docs[engine] = json.loads((tmp_path / engine / "results.json").read_text())["results"]
    assert [(r["policy"], r["scenario"]) for r in docs["ray"]] == [
        ("random", "singular"), ("antipodal", "singular"), ("random", "isolated"), ("antipodal", "isolated")]
    assert all(r["attempts"] for r in docs["ray"])
    assert _without_timing(docs["ray"]) == _without_timing(docs["local"])


def test_evaluate_refuses_record_with_ray(tmp_path):
    proc = cli("evaluate", "--policy", "random", "--engine", "ray", "--record", str(tmp_path / "e.mcap"), check=2)
    assert proc.stderr.strip().splitlines() == [
        "metagrasp evaluate: error: --record: not with --engine ray (the attempts stay on the nodes); "
        "record a local run"]
    assert not (tmp_path / "e.mcap").exists()


@pytest.mark.slow
def test_bench_compares_ray_with_the_local_pool():
    """``tools/bench_collect.py --engine ray``: both engines per worker count, their ratio and the 1 -> 2 scaling."""
    pytest.importorskip("ray")
    out = run_python("tools/bench_collect.py", "--engine", "ray", "--workers", "1,2", "--trials", "2", "--rounds", "1",
                     "--image-size", str(SIZE), "--profile", "fast", "--objects", "blocks", check=0, timeout=600).stdout
    rows = {tuple(line.split()[:2]): line.split() for line in out.splitlines() if line.split()[:2] in (
        ["1", "local"], ["1", "ray"], ["2", "local"], ["2", "ray"])}
    assert len(rows) == 4, out
    for (workers, _), cells in rows.items():
        assert int(cells[2]) >= 2 * int(workers) and float(cells[3]) > 0 and float(cells[4]) > 0, out
    assert rows[("2", "ray")][5].endswith("x"), out  # the ray/local ratio of steady trials/s
    assert "scaling local 1 -> 2 workers:" in out and "ray 1 -> 2 workers:" in out, out
