"""Exports to other ecosystems' dataset formats: LeRobot v3.0 (:mod:`~mgdata.export.lerobot`).

Needs pyarrow (the optional extra ``metagrasp[lerobot]``), imported only when an export runs.
"""

from mgdata.export.lerobot import (ACTION_NAMES, CODEBASE_VERSION, IMAGE_FEATURES, RECORD_FEATURE, TASKS,
                                   LeRobotExport, export_lerobot, features, read_lerobot)

__all__ = ["ACTION_NAMES", "CODEBASE_VERSION", "IMAGE_FEATURES", "RECORD_FEATURE", "TASKS", "LeRobotExport",
           "export_lerobot", "features", "read_lerobot"]
