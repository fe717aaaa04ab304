"""The simulated world: SAPIEN scene and camera, gripper, object sets, layouts, one grasp trial.

Only :mod:`~mgrobot.sim.constants` is re-exported here: it needs no SAPIEN, so the CLIs can offer
its names as choices. The other modules are imported by their paths.
"""

from mgrobot.sim.constants import (AUTO_METRES_MAX, AUTO_MM_MIN, COLLECTORS, MAX_OPENING, PROFILES, SET_NAMES, TEXTURES,
                                   UNITS, WORKERS_PER_CPU)

__all__ = ["AUTO_METRES_MAX", "AUTO_MM_MIN", "COLLECTORS", "MAX_OPENING", "PROFILES", "SET_NAMES", "TEXTURES", "UNITS",
           "WORKERS_PER_CPU"]
