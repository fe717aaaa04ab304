"""The simulated world: SAPIEN scene and camera, gripper, object sets, layouts, one grasp trial.

Only :mod:`~mgrobot.sim.constants` is re-exported here: it needs no SAPIEN, so the CLIs can offer
its names as choices. The other modules are imported by their paths.
"""

from mgrobot.sim.constants import COLLECTORS, MAX_OPENING, PROFILES, SET_NAMES, TEXTURES

__all__ = ["COLLECTORS", "MAX_OPENING", "PROFILES", "SET_NAMES", "TEXTURES"]
