"""Plain helpers the test files share: paths, the CLI in a fresh process, shard and log writers, children to kill.

Fixtures built on them are in ``conftest.py``; the grasp-marker images are in ``markers.py``.
"""

from __future__ import annotations

import hashlib
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Callable, Iterable

from mgdata.mcap import McapWriter, mcap_summary
from mgdata.zarr import ZarrWriter

REPO = Path(__file__).resolve().parents[1]
KIT = REPO.parent / "shared" / "objects" / "kit"  # real KIT scans where shared/ lies beside the repository
CLI_TIMEOUT = 300  # s: a verb at test size takes seconds; a hung one fails the test instead of stalling the suite


def python_env() -> dict:
    """The environment with this checkout first on ``PYTHONPATH``, for children run from anywhere."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


def run_python(*argv, check: int | None = None, timeout: float = CLI_TIMEOUT, **run_kw) -> subprocess.CompletedProcess:
    """``python ARGV`` in a fresh process from the repository root, this checkout importable, output captured as text.

    ``check``: the exit code it must end with (the assertion shows its output).
    """
    proc = subprocess.run([sys.executable, *map(str, argv)], cwd=REPO, env=python_env(), capture_output=True,
                          text=True, timeout=timeout, **run_kw)
    if check is not None:
        assert proc.returncode == check, proc.stdout + proc.stderr
    return proc


def cli(*args, **kw) -> subprocess.CompletedProcess:
    """``python -m metagrasp.cli ARGS``, the console entry point, through :func:`run_python`."""
    return run_python("-m", "metagrasp.cli", *args, **kw)


def write_shard(path, episodes: Iterable, size: int = 64, block: int = 8, **writer_kw) -> list:
    """Append ``episodes`` to the Zarr shard at ``path`` (made or resumed) of ``size``² images; returns them."""
    episodes = list(episodes)
    with ZarrWriter(path, block=block, image_size=(size, size), **writer_kw) as w:
        for e in episodes:
            w.append(e)
    return episodes


def write_log(path, episodes: Iterable, **writer_kw):
    """Write ``episodes`` to a new MCAP log at ``path``; returns the path."""
    with McapWriter(path, **writer_kw) as w:
        for e in episodes:
            w.write(e)
    return path


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for a server a test starts)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_python(*argv, **popen_kw) -> subprocess.Popen:
    """``python ARGV`` (``-c CODE …`` or ``-m MODULE …``) started from the repository root, this checkout importable.

    The child gets SIGINT's default action, as a program started from a terminal has: where the test run
    itself ignores it (a job started in the background by a non-interactive shell), a child would inherit
    that, and a Ctrl-C test would wait forever for a run that cannot be interrupted."""
    popen_kw.setdefault("preexec_fn", _default_sigint)
    return subprocess.Popen([sys.executable, *map(str, argv)], cwd=REPO, env=python_env(), **popen_kw)


def wait_for(proc: subprocess.Popen, condition: Callable[[], bool], timeout: float, what: str = "the child") -> None:
    """Poll ``condition`` until it holds; fail if ``proc`` ends first or ``timeout`` seconds pass."""
    deadline = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None:
            err = proc.stderr.read()[-2000:] if proc.stderr else ""
            raise AssertionError(f"{what} ended (exit {proc.returncode}) before it got there: {err}")
        assert time.monotonic() < deadline, f"{what} made no progress in {timeout} s"
        time.sleep(0.005)


def sigkill(proc: subprocess.Popen, group: bool = False, timeout: float = 30) -> int:
    """SIGKILL ``proc`` (with ``group``, its whole process group) unless it ended, reap it, close its pipes.

    Returns its exit status: ``-signal.SIGKILL`` when this kill ended it.
    """
    try:
        if group:
            os.killpg(proc.pid, signal.SIGKILL)
        elif proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
    except ProcessLookupError:  # the group is gone already
        pass
    proc.wait(timeout=timeout)
    for pipe in (proc.stdin, proc.stdout, proc.stderr):
        if pipe is not None:
            pipe.close()
    return proc.returncode


def exit_after(proc: subprocess.Popen, stop: int, timeout: float = 60) -> int:
    """Send ``stop`` to ``proc`` and return its exit status; past ``timeout`` (a loaded machine gets
    that much) kill it and fail with the end of what it wrote to stderr."""
    proc.send_signal(stop)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"still running {timeout:.0f} s after signal {stop}; stderr ends: {(err or '')[-1500:]}")


def digest(*paths) -> dict:
    """Every file under ``paths`` (files or folders) with its SHA-256: equal digests, identical bytes."""
    out = {}
    for root in map(Path, paths):
        for p in sorted([root] if root.is_file() else root.rglob("*")):
            if p.is_file():
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def logged_count(out: Path) -> int:
    """Episodes the MCAP parts in ``out`` hold right now (while a collector may be writing them)."""
    total = 0
    for part in Path(out).glob("*.mcap"):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                total += mcap_summary(part)["episodes"]
        except Exception:  # caught mid-write: look again next time
            pass
    return total


def mounted_tmpfs(folder: Path, size: str):
    """Yield ``folder`` with a ``size`` tmpfs mounted on it (e.g. ``"192k"``), unmounted after; skip the
    test where the kernel refuses the mount (no root / CAP_SYS_ADMIN, e.g. an unprivileged container)."""
    import pytest

    folder.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True,
                          text=True, timeout=30)
    if done.returncode:
        pytest.skip(f"this kernel refuses a tmpfs mount here ({done.stderr.strip()})")
    yield folder
    subprocess.run(["umount", "-l", str(folder)], capture_output=True, timeout=30)


def main_code(argv) -> int:
    """The real ``metagrasp`` entry point, in this process; argparse's exits become exit codes."""
    import metagrasp.cli

    try:
        return metagrasp.cli.main(argv)
    except SystemExit as e:
        return e.code
