"""``--resume`` closes what a killed session left open, so the folder validates clean again.

A killed worker's MCAP part has no summary or footer: its complete episodes are readable (and
recovered into the shard), but ``metagrasp validate`` rightly calls the file truncated. Before the
workers start, a resume rewrites each cut part's complete episodes into a closed file of the same
name (a temporary renamed over it, so a kill during the repair leaves the cut part as it was) and
removes a cut part that holds no complete episode; what it did goes into the session's line of
collect.json. Nothing recoverable is dropped: the bytes after the last complete episode belonged
to the episode in flight, which the resume collects again. The rewrite is ``migrate``'s recovery
(:func:`mgdata.migrate.rewrite_mcap`): one pass, images copied byte for byte, and the mesh
attachments of the episodes kept carried over, so the repaired part still replays its real meshes.
"""

from __future__ import annotations

import os
from pathlib import Path

from mgdata.files.atomic import atomic_path
from mgdata.mcap import mcap_summary
from mgdata.migrate import rewrite_mcap, upgrade

__all__ = ["PART_GLOB", "logged_episodes", "repair_cut_logs"]

#: The MCAP parts of a collection folder (``mgdata.datasets.recording.part_name``).
PART_GLOB = "shard-[0-9][0-9][0-9].part-[0-9][0-9][0-9].mcap"


def logged_episodes(out: str | os.PathLike) -> int:
    """The complete episodes the MCAP parts of ``out`` hold (each episode is logged once): the folder's
    count for a session line written before the workers report theirs."""
    return sum(mcap_summary(part)["episodes"] for part in Path(out).glob(PART_GLOB))


def repair_cut_logs(out: str | os.PathLike, worker: int | None = None) -> list[dict]:
    """Close every cut MCAP part in ``out`` (only worker ``worker``'s where given: a retried Ray task
    repairs its own while the other workers write theirs); returns one record per part repaired or removed."""
    done = []
    pattern = PART_GLOB if worker is None else f"shard-{worker:03d}.part-[0-9][0-9][0-9].mcap"
    for part in sorted(Path(out).glob(pattern)):
        summary = mcap_summary(part)
        if not summary["truncated"]:
            continue
        size = part.stat().st_size
        if not summary["episodes"]:
            part.unlink()
            done.append({"part": part.name, "cut_bytes": size, "episodes": 0,
                         "action": "removed (no complete episode)"})
            continue
        with atomic_path(part) as tmp:
            n = rewrite_mcap(str(part), str(tmp), upgrade, recover=True)
        done.append({"part": part.name, "cut_bytes": size, "episodes": n, "action": "rewritten closed"})
    return done
