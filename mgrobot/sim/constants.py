"""Names and sizes the simulation fixes, importable without SAPIEN: the CLIs offer them as choices
before any simulator starts, and every module that checks a setting checks it against these."""

from __future__ import annotations

__all__ = ["COLLECTORS", "MAX_OPENING", "PROFILES", "SET_NAMES", "TEXTURES"]

#: Collection rules: the corrective grasp strategy, and the random rule (the No-CGS ablation).
COLLECTORS = ("cgs", "random")
#: Physics and motion profiles of :func:`mgrobot.sim.gripper.build_workspace`.
PROFILES = ("default", "fast")
#: The embedded object sets of :func:`mgrobot.sim.objects.object_set`.
SET_NAMES = ("train", "household", "adversarial", "blocks")
#: Workspace textures of :class:`mgrobot.sim.scene.GraspScene`; "grey" is the paper's plain workspace.
TEXTURES = ("grey", "checker", "wood", "speckle", "cloth")
#: m: the RG2-like gripper's widest opening (85 mm in the authors' release).
MAX_OPENING = 0.085
