"""One writer per collection folder: an advisory lock file that names its owner.

The lock is ``flock`` on ``FOLDER/.metagrasp.lock``: the kernel releases it when the owning
process and every child it forked are gone, so a killed run never leaves a lock that blocks the
next one (a stale file stays, unlocked, and is simply taken over). The file records pid, host,
start time and command line so that a refused second writer can say who holds the folder.
flock does not work across machines on every network file system; the host is recorded so the
message still names the other machine.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from mgdata.errors import DataError

__all__ = ["LOCK_FILE", "FolderLock", "lock_owner", "refuse_if_held"]

LOCK_FILE = ".metagrasp.lock"


def lock_owner(folder: str | os.PathLike) -> dict | None:
    """What the lock file of ``folder`` says about its (last) owner, or None."""
    try:
        return json.loads((Path(folder) / LOCK_FILE).read_text() or "null")
    except (OSError, ValueError):
        return None


def _held(folder: Path) -> DataError:
    """The refusal a second writer gets: who holds ``folder``, since when, running what."""
    owner = lock_owner(folder) or {}
    who = f"pid {owner.get('pid', '?')} on {owner.get('host', '?')}"
    since = owner.get("started")
    return DataError(f"{folder}: another writer holds this folder ({who}"
                     f"{', since ' + since if since else ''}: {owner.get('command', '?')}); "
                     f"wait for it to finish or stop it, then run again")


def refuse_if_held(folder: str | os.PathLike) -> None:
    """Raise the lock's refusal where another process holds ``folder``; take no lock and write nothing
    (a probe for a reader that finds the folder's record in a state only a running writer explains)."""
    folder = Path(folder)
    try:
        fd = os.open(folder / LOCK_FILE, os.O_RDONLY)
    except FileNotFoundError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # closing the descriptor drops it again
    except BlockingIOError:
        if (lock_owner(folder) or {}).get("pid") != os.getpid():
            raise _held(folder) from None
    finally:
        os.close(fd)


class FolderLock:
    """Hold ``folder`` for one writer: ``with FolderLock(out): ...``; a second holder gets a DataError."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self._fd: int | None = None

    def acquire(self) -> "FolderLock":
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _held(self.folder) from None
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        self._fd = fd
        return self

    def fileno(self) -> int:
        """The locked file's descriptor, for a child process that must hold the lock too (flock follows
        the open file, so the folder stays locked until its last holder is gone)."""
        if self._fd is None:
            raise DataError(f"{self.path}: not locked")
        return self._fd

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
