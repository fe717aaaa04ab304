"""``metagrasp view``: a dataset in Rerun, one episode per step. Needs no simulator."""

from __future__ import annotations

from typing import Iterable

from mgdata.records import Episode

from mgrobot.replay.rerun_log import close_recording, log_episode, open_recording

__all__ = ["view"]


def view(episodes: Iterable[Episode], save: str | None = None, limit: int | None = None) -> int:
    """Log episodes one per timeline step to ``save`` (.rrd) or a spawned viewer; returns how many."""
    rec = open_recording("view", save)
    n = 0
    for n, ep in enumerate(episodes, 1):
        log_episode(rec, ep, n - 1)
        if limit and n >= limit:
            break
    close_recording(rec)
    return n
