"""Fixtures any test file may ask for; the plain helpers under them are in ``helpers.py``."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from helpers import sigkill, start_python

MAX_WORKERS = 4  # each worker holds torch and SAPIEN (~1.5 GB) and its tests start children of their own

if os.environ.get("PYTEST_XDIST_WORKER"):
    # Two workers on two cores: torch's default of one OpenMP thread per core makes each spin-wait for the
    # other's (10x slower steps, see one_thread); an explicit OMP_NUM_THREADS still wins. CLI children inherit it.
    os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts): one worker per core, up to MAX_WORKERS, for a run over several
    test files; none (a plain in-process run) for one file or named tests, which ``--dist loadfile`` keeps
    on one worker anyway. PYTEST_XDIST_AUTO_NUM_WORKERS still decides where it is set."""
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return None
    files = {a.split("::")[0] for a in config.args}
    if len(files) < 2 and not any(Path(f).is_dir() for f in files):
        return 0
    return max(1, min(MAX_WORKERS, len(os.sched_getaffinity(0))))


@pytest.fixture(scope="session", autouse=True)
def private_cache(tmp_path_factory):
    """Collision decompositions go to a cache of this test session, never the user's ``~/.cache``
    (CLI children inherit the variable); a test that needs a cold cache sets its own. Parallel workers
    share one (its files are written atomically), so each mesh is decomposed once per run."""
    before = os.environ.get("METAGRASP_CACHE")
    if os.environ.get("PYTEST_XDIST_WORKER"):  # basetemp is RUN/popen-gwN: RUN is the whole run's
        shared = tmp_path_factory.getbasetemp().parent / "cache"
        shared.mkdir(exist_ok=True)
        os.environ["METAGRASP_CACHE"] = str(shared)
    else:
        os.environ["METAGRASP_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield
    if before is None:
        os.environ.pop("METAGRASP_CACHE", None)
    else:
        os.environ["METAGRASP_CACHE"] = before


@pytest.fixture(scope="module")
def one_thread():
    """Small convolutions on one thread: two OpenMP threads on a shared 2-core box spin-wait each
    other into 10× slower steps (measured here); the results are the same."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def python_child():
    """``start(*argv, **popen_kw)`` runs ``python ARGV`` (see ``helpers.start_python``); whatever it started
    still runs at teardown is SIGKILLed (the process group of one that started a session), reaped and closed."""
    started = []

    def start(*argv, **popen_kw) -> subprocess.Popen:
        proc = start_python(*argv, **popen_kw)
        started.append((proc, bool(popen_kw.get("start_new_session"))))
        return proc

    yield start
    for proc, group in started:
        sigkill(proc, group=group)
