"""``metagrasp view``: a dataset in Rerun, one episode per step. Needs no simulator."""

from __future__ import annotations

from typing import Iterable

import rerun.blueprint as rrb

from mgdata.records import Episode

from mgrobot.replay.rerun_log import episode_views, log_episode, recording

__all__ = ["view", "view_blueprint"]


def view_blueprint() -> rrb.Blueprint:
    """Pre and post with their masks and grasp side by side, the record below, paged by ``episode``."""
    return rrb.Blueprint(episode_views(), rrb.TimePanel(timeline="episode"), collapse_panels=False)


def view(episodes: Iterable[Episode], save: str | None = None, limit: int | None = None) -> int:
    """Log episodes one per timeline step to ``save`` (.rrd, written whole or not at all) or a spawned
    viewer; returns how many."""
    n = 0
    with recording("view", save, view_blueprint()) as rec:
        for n, ep in enumerate(episodes, 1):
            log_episode(rec, ep, n - 1)
            if limit and n >= limit:
                break
    return n
