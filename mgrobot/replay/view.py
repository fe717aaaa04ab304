"""``metagrasp view``: a dataset in Rerun, one episode per step. Needs no simulator."""

from __future__ import annotations

import itertools
from typing import Iterable

import rerun.blueprint as rrb

from mgdata.records import Episode

from mgrobot.replay.rerun_log import episode_views, log_episodes, recording

__all__ = ["BATCH", "view", "view_blueprint"]

BATCH = 256  # episodes sent as one column per entity: few large chunks instead of a row each


def view_blueprint() -> rrb.Blueprint:
    """Pre and post with their masks and grasp side by side, the record below, paged by ``episode``."""
    return rrb.Blueprint(episode_views(), rrb.TimePanel(timeline="episode"), collapse_panels=False)


def view(episodes: Iterable[Episode], save: str | None = None, limit: int | None = None) -> int:
    """Log episodes one per timeline step to ``save`` (.rrd, written whole or not at all) or a spawned
    viewer; returns how many."""
    episodes = iter(episodes) if not limit else itertools.islice(episodes, limit)
    n = 0
    with recording("view", save, view_blueprint()) as rec:
        while batch := list(itertools.islice(episodes, BATCH)):
            log_episodes(rec, batch, n)
            n += len(batch)
    return n
