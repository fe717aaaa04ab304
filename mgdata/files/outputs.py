"""One output policy for every verb, checked from the arguments alone before any work starts.

An output that is one of the inputs is always refused (writing it would destroy what is being
read); an output that exists is refused unless the verb was given ``--force``; its folder is
created (as ``--out`` always did) and must be writable. The write itself then goes through
:mod:`mgdata.files.atomic`, so a failure leaves the old file or nothing, never half a file.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from mgdata.errors import DataError

__all__ = ["claim_output", "is_url", "removed_if_failed", "same_path"]


def is_url(path: str | os.PathLike) -> bool:
    """An fsspec URL (``s3://…``, ``file://…``) rather than a local path."""
    return "://" in str(path)


def same_path(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two local paths name the same file or folder (links and ``..`` resolved)."""
    if is_url(a) or is_url(b):
        return str(a).rstrip("/") == str(b).rstrip("/")
    pa, pb = Path(a), Path(b)
    try:
        if pa.exists() and pb.exists():
            return os.path.samefile(pa, pb)
    except OSError:
        pass
    return pa.resolve() == pb.resolve()


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def claim_output(path: str | os.PathLike, inputs: Iterable[str | os.PathLike] = (), *, force: bool = False,
                 folder: bool = False, flag: str = "--force") -> Path:
    """Check that ``path`` may be written; make its parent folder. Raises :class:`DataError` with the fix.

    ``folder``: the output is a folder (a Zarr store, a report directory), so an existing plain
    file there is refused even with ``force``, and vice versa. ``flag`` names the verb's way to
    allow replacing an existing output.
    """
    path = Path(path)
    for src in inputs:
        if is_url(src):
            continue
        if same_path(path, src) or (Path(src).is_dir() and _inside(path, Path(src))):
            raise DataError(f"{path}: is the input {src}; choose another output, the input is never overwritten")
    if path.exists() or path.is_symlink():
        if folder and not path.is_dir():
            raise DataError(f"{path}: exists and is a file, the output is a folder; choose another name")
        if not folder and path.is_dir():
            raise DataError(f"{path}: is a folder, the output is a file; give a file name")
        if not force:
            raise DataError(f"{path}: exists; pass {flag} to replace it, or choose another name")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise DataError(f"{parent}: is a file, so {path.name} cannot be written inside it") from None
    except OSError as e:
        raise DataError(f"{parent}: cannot create the output folder ({e.strerror})") from None
    if not os.access(parent, os.W_OK):
        raise DataError(f"{parent}: not writable (read-only file system or no permission); choose another output")
    return path


@contextmanager
def removed_if_failed(*paths: str | os.PathLike | None) -> Iterator[None]:
    """Run a block that may create the folders down to each of ``paths`` (None: none); where it fails,
    remove those of them it created that are still empty, deepest first: a failed verb leaves no empty
    output folder behind, and a folder that holds anything stays."""
    made = []
    for path in filter(None, paths):
        folder = Path(path).absolute()
        while not folder.exists() and folder != folder.parent:
            made.append(folder)
            folder = folder.parent
    try:
        yield
    except BaseException:
        for folder in made:
            try:
                folder.rmdir()
            except OSError:
                pass
        raise
