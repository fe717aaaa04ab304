"""``metagrasp migrate``: run the hops of :mod:`mgdata.migrate.hops` over a whole file of any format that migrates.

Each format says how its files are upgraded (:class:`mgdata.formats.Migration`: the versions a
file carries, how it is rewritten, whether it can be cut); this module only chains the hops and
keeps the file safe. The upgraded copy is written beside the original through
:func:`mgdata.files.atomic.atomic_path` and renamed over it only when complete, so an interrupted
migration leaves the old file as it was.

A truncated file (an MCAP log whose collector was killed mid-write) is recovered by the same
command with ``--out``: every complete episode is kept, the one in flight is dropped, and the new
file is closed properly. In place it is refused, because the cut tail would be dropped from the
only copy.
"""

from __future__ import annotations

import os
import shutil
from typing import Iterator

from mgdata.files.atomic import atomic_path
from mgdata.errors import DataError, VersionError
from mgdata.formats import format_of, formats
from mgdata.migrate.hops import chain, upgrade
from mgdata.episode.schema import CURRENT

__all__ = ["VersionError", "migrate_path"]


def migrate_path(path: str, out: str | None = None, dry_run: bool = False, overwrite: bool = False) -> Iterator[str]:
    """Upgrade ``path`` (in place, or into ``out``; an existing ``out`` only with ``overwrite``), yielding one
    line per step for the user. A truncated file is recovered into ``out``."""
    fmt = format_of(path)
    how = fmt.migrate
    if how is None:
        *some, last = [f.migrate.files for f in formats() if f.migrate is not None]
        able = f"{', '.join(some)} and {last}" if some else last
        raise DataError(f"{path}: a {fmt.name} file; migrate upgrades {able} only")
    cut = how.cut(path) if how.cut is not None else None
    versions = how.versions(path)
    hops = [h for schema, version in versions for h in chain(schema, version)]
    name = versions[0][0]
    if out and os.path.exists(out) and not overwrite:
        raise DataError(f"{out}: already exists; pass --force to replace it, or choose a new --out")
    recover = (f"`metagrasp migrate {path} --out NEW{fmt.suffix or ''}` (keeps every complete episode, leaves "
               f"{path} as it is)")
    if cut and not out and not dry_run:  # current or not, a cut file is never finished in place
        what = "recover and migrate it in one step with" if hops else "recover it with"
        raise DataError(f"{path}: {cut}; {what} {recover}")
    if cut and not out and not hops:
        yield f"{path}: already at {name} v{CURRENT[name]} but {cut}; recover it with {recover}"
        return
    if not hops and not (cut and out):
        yield f"{path}: already at {name} v{CURRENT[name]}, nothing to do"
        if out and not dry_run:
            _copy(path, out, overwrite)
            yield f"copied to {out}"
        return
    for h in hops:
        yield f"{h.schema} v{h.source} → v{h.target}: {h.why}"
    if cut:
        yield f"{path}: {cut}; every complete episode is kept, the one in flight is dropped"
    if dry_run:
        return
    target = out or path
    with atomic_path(target) as tmp:
        n = how.rewrite(path, str(tmp), upgrade, bool(cut))
    if cut:
        yield f"recovered {n} complete episodes of {path} into {target} (v{CURRENT[name]})"
    else:
        yield f"migrated {path} → {target} (v{CURRENT[name]})"


def _copy(src: str, dst: str, overwrite: bool = False) -> None:
    if os.path.exists(dst) and not overwrite:
        raise DataError(f"{dst}: already exists; choose a new --out")
    with atomic_path(dst) as tmp:
        (shutil.copytree if os.path.isdir(src) else shutil.copyfile)(src, tmp)
