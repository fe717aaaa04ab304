"""Names and sizes the simulation fixes, importable without SAPIEN: the CLIs offer them as choices
before any simulator starts, and every module that checks a setting checks it against these."""

from __future__ import annotations

__all__ = ["AUTO_METRES_MAX", "AUTO_MM_MIN", "COLLECTORS", "COLLISIONS", "DEPTH_FRACTION", "FINGER_THICKNESS",
           "GRASP_DEPTH", "MAX_OPENING", "MIN_GAP", "MIN_TIP_HEIGHT", "PAD_WIDTH", "PROCEDURAL", "PROCEDURAL_SIZE",
           "PROFILES", "RESTS", "SET_NAMES", "TEXTURES", "UNITS", "WORKERS_PER_CPU"]

#: Collection rules: the corrective grasp strategy, and the random rule (the No-CGS ablation).
COLLECTORS = ("cgs", "random")
#: How a mesh file's object collides (``--collision``, :mod:`mgrobot.sim.collision`): auto (the file's convex
#: pieces where it holds several, else CoACD), coacd (convex decomposition, cached), parts (the file's
#: pieces), hull (one convex hull: fast, but it fills every concavity).
COLLISIONS = ("auto", "coacd", "parts", "hull")
#: Physics and motion profiles of :func:`mgrobot.sim.gripper.build_workspace`.
PROFILES = ("default", "fast")
#: How objects come to lie on the table: dropped from a random 3-D orientation and settled (the paper's
#: "placed in a random pose"), or broadest side down with a random yaw.
RESTS = ("random", "broadest")
#: The embedded object sets of :func:`mgrobot.sim.objects.object_set`.
SET_NAMES = ("train", "household", "adversarial", "blocks")
#: The generated set of :mod:`mgrobot.sim.procedural`: ``procedural``, ``procedural:N``, ``procedural:N:SEED``.
PROCEDURAL = "procedural"
#: Objects in ``procedural`` without an N (distinct objects, so a 6,370-sample collection rarely repeats one).
PROCEDURAL_SIZE = 2000
#: Workspace textures of :class:`mgrobot.sim.scene.GraspScene`; "grey" is the paper's plain workspace.
TEXTURES = ("grey", "checker", "wood", "speckle", "cloth")
#: m: the RG2-like gripper's widest opening (85 mm in the authors' release).
MAX_OPENING = 0.085
#: m: a closed gap at most this wide reads as an empty grasp (a hold needs the gap inside (MIN_GAP, MAX_OPENING)).
MIN_GAP = 0.005
#: m: its fingers' thickness along the closing line, and their pads' extent across it.
FINGER_THICKNESS = 0.008
PAD_WIDTH = 0.02
#: How far the fingertips come down: at most GRASP_DEPTH (m) below the highest point under the open
#: fingers' sweep, at most DEPTH_FRACTION of that height, never below MIN_TIP_HEIGHT (m) over the table.
GRASP_DEPTH = 0.05
DEPTH_FRACTION = 0.6
MIN_TIP_HEIGHT = 0.004
#: Length units of mesh files (``--units``): auto decides from the largest extent, see the two bounds.
UNITS = ("auto", "m", "mm")
#: ``--units auto``: a mesh at most this many units across is read as metres (1 m: already too big to grasp).
AUTO_METRES_MAX = 1.0
#: ``--units auto``: a mesh more than this many units across is read as millimetres (a 2 cm object or larger);
#: between the two bounds (a 10 cm object in centimetres, a 5 mm one in millimetres) auto refuses to guess.
AUTO_MM_MIN = 20.0
#: ``collect --workers``: at most this many worker processes per CPU (more only queue for the same cores).
WORKERS_PER_CPU = 4
