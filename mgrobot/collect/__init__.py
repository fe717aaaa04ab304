"""Data collection: the corrective grasp strategy (or the random rule) in parallel workers.

:mod:`~mgrobot.collect.config` says what a collection is, :mod:`~mgrobot.collect.worker` runs one
worker's id range, :mod:`~mgrobot.collect.pool` runs the workers as local processes while it holds
the folder's lock, :mod:`~mgrobot.collect.engine_ray` as Ray tasks on a cluster (ray is imported
only when it runs); :mod:`~mgrobot.collect.resources` bounds what a run may ask of the machine and
:mod:`~mgrobot.collect.repair` closes the logs a killed run left cut. None of them imports SAPIEN
at module level: a worker does when it builds its scene.
"""

from mgrobot.collect.config import (COLLECT_FILE, CollectConfig, check_run, prepare_run, shard_name, stored_config,
                                    write_record)
from mgrobot.collect.engine_ray import collect_ray
from mgrobot.collect.pool import CollectSummary, ProgressBar, collect, run_collection
from mgrobot.collect.repair import repair_cut_logs
from mgrobot.collect.resources import check_resources
from mgrobot.collect.worker import Collector, WorkerStats, collect_worker, fill

__all__ = ["COLLECT_FILE", "CollectConfig", "CollectSummary", "Collector", "WorkerStats", "check_resources",
           "check_run", "collect", "collect_ray", "collect_worker", "fill", "prepare_run", "ProgressBar",
           "repair_cut_logs", "run_collection", "shard_name", "stored_config", "write_record"]
