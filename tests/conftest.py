"""Fixtures any test file may ask for; the plain helpers under them are in ``helpers.py``."""

from __future__ import annotations

import subprocess

import pytest

from helpers import sigkill, start_python


@pytest.fixture(scope="session", autouse=True)
def private_cache(tmp_path_factory):
    """Collision decompositions go to a cache of this test session, never the user's ``~/.cache``
    (CLI children inherit the variable); a test that needs a cold cache sets its own."""
    import os

    before = os.environ.get("METAGRASP_CACHE")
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
