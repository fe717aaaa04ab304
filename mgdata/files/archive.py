"""Zip archives checked member by member, without torch.

``torch.save`` writes a checkpoint as a zip archive whose every member carries a CRC-32, but
torch's reader never compares it: a flipped byte in the weights loads as a wrong number. Reading
each member once against its CRC finds that (10–20 ms for the shipped 3.4 MB network). The
check needs only :mod:`zipfile`, so ``mgmodel`` runs it on every load and ``metagrasp validate``
runs it on a checkpoint without importing torch.
"""

from __future__ import annotations

import os
import zipfile
import zlib
from pathlib import Path

from mgdata.errors import DataError

__all__ = ["CHECKPOINT_SUFFIXES", "check_archive", "is_torch_archive", "member_name"]

#: File names taken for checkpoints whatever their bytes (a damaged one may no longer look like a zip).
CHECKPOINT_SUFFIXES = (".pt", ".pth")

_CHUNK = 1 << 20


def member_name(name: str) -> str:
    """A member as torch names it: ``data/80``, without the archive's top folder (the file name at save time)."""
    return name.split("/", 1)[1] if "/" in name else name


def is_torch_archive(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a local zip archive laid out as ``torch.save`` writes one (a ``data.pkl`` member)."""
    path = Path(path)
    if not path.is_file() or not zipfile.is_zipfile(path):
        return False
    try:
        with zipfile.ZipFile(path) as z:
            return any(member_name(n) == "data.pkl" for n in z.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def check_archive(path: str | os.PathLike) -> int:
    """Read every member of the zip archive ``path`` against its CRC-32; returns the member count.

    A damaged archive is a :class:`DataError` naming the file and the first damaged member."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
            for info in infos:
                try:
                    with z.open(info) as f:
                        while f.read(_CHUNK):
                            pass
                except (zipfile.BadZipFile, EOFError, zlib.error, NotImplementedError) as e:
                    what = "fails its CRC-32 check" if "CRC" in str(e) else f"cannot be read ({e})"
                    raise DataError(f"{path}: damaged: member {member_name(info.filename)} {what}; the file changed "
                                    f"after it was written (restore a copy or write it again)") from None
    except zipfile.BadZipFile as e:
        raise DataError(f"{path}: not a readable zip archive ({e})") from None
    return len(infos)
