"""One way to write an output: into a temporary name in its own folder, renamed onto the target when done.

A reader never sees a half-written file or folder, and a killed writer leaves only a temporary
whose name carries its pid (``.NAME.tmp-PID.EXT``), which :func:`remove_stale` (called by every
:func:`atomic_path`) recognises and deletes once that process is gone. The temporary keeps the
target's extension, because some writers (cv2, Rerun) choose their format by it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

__all__ = ["atomic_path", "remove_stale", "temporary_name", "write_bytes", "write_json", "write_png", "write_text"]

_TEMP = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)(?P<ext>\.[^.]*)?$")


def temporary_name(path: str | os.PathLike, pid: int | None = None) -> Path:
    """The temporary that :func:`atomic_path` writes for ``path`` (in the same folder, so the rename is atomic)."""
    path = Path(path)
    ext = path.suffix
    stem = path.name[: len(path.name) - len(ext)] if ext else path.name
    return path.with_name(f".{stem}.tmp-{os.getpid() if pid is None else pid}{ext}")


def _aside_name(path: Path, pid: int | None = None) -> Path:
    """Where :func:`atomic_path` moves a folder it replaces until the new one is in place."""
    return temporary_name(path.with_name(f"{path.name}.old"), pid)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def remove_stale(path: str | os.PathLike) -> list[Path]:
    """Delete the temporaries of ``path`` left by processes that no longer run; returns what was removed."""
    path = Path(path)
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        m = _TEMP.match(entry.name)
        if not m or entry.name not in (temporary_name(path, int(m["pid"])).name,
                                       _aside_name(path, int(m["pid"])).name):
            continue
        if int(m["pid"]) != os.getpid() and not _alive(int(m["pid"])):
            _remove(entry)
            removed.append(entry)
    return removed


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield the temporary to write (a file or a folder); rename it onto ``path`` if the block succeeds.

    On any exception the temporary is removed and ``path`` is untouched. The parent folder is
    created. Whether an existing ``path`` may be replaced is the caller's decision, made before.
    A folder being replaced is first renamed aside and deleted only once the new one is in place,
    so a kill never leaves half of the old folder.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    tmp = temporary_name(path)
    _remove(tmp)
    try:
        yield tmp
        if tmp.is_dir() and path.is_dir():
            aside = _aside_name(path)
            os.replace(path, aside)
            os.replace(tmp, path)
            _remove(aside)
        else:
            os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: str | os.PathLike, doc, indent: int | None = 2) -> None:
    write_text(path, json.dumps(doc, indent=indent) + "\n")


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an RGB picture (its format from the name's extension), encoded in memory and renamed into place,
    so a full disk is an OSError naming the file, never a half-written picture or a libpng message."""
    import cv2  # on first use: the CLI imports this module to parse arguments

    ext = os.path.splitext(str(path))[1] or ".png"
    try:
        ok, data = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    except cv2.error:
        ok = False
    if not ok:
        from mgdata.errors import DataError
        raise DataError(f"{path}: cannot write an image with the extension {ext!r}; use .png")
    write_bytes(path, data.tobytes())
