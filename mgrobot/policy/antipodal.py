"""``antipodal``: the analytic baseline, and ``antipodal-oracle``: the same planner on exact perception.

Candidates on the mask are scored by the image-space antipodal rule (paper eq. 5–7), those wider
than the opening rejected, fingers kept off neighbours. The oracle reads the simulator's exact
images and instance masks whatever the sensor (:attr:`~mgrobot.policy.base.Policy.oracle`): for
study only, no robot could run it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mgdata.episode.records import N_ANGLES, angle_of_index

from mgrobot.policy.base import GraspPlan, Policy, PolicyObservation
from mgrobot.policy.geometry import MaskView, fingers_hit, object_views, within_reach
from mgrobot.policy.registry import register_policy
from mgrobot.sim.antipodal import fingertip_height
from mgrobot.sim.constants import FINGER_THICKNESS, MAX_OPENING, MIN_GAP, PAD_WIDTH

__all__ = ["AntipodalCandidate", "AntipodalConfig", "AntipodalOraclePolicy", "AntipodalPolicy"]


@dataclass(frozen=True)
class AntipodalConfig:
    """Candidate sampling and scoring. Defaults match the RG2-like gripper of :mod:`mgrobot.sim.gripper`."""

    candidates: int = 48  # pixels sampled on the mask; each is tried at 8 orientations
    refine: int = 8  # best candidates re-checked on the two pad edges
    tol_deg: float = 15.0
    max_opening: float = MAX_OPENING
    min_width: float = MIN_GAP  # a grasp this narrow would close to a gap the gripper reads as empty
    finger_thickness: float = FINGER_THICKNESS
    pad_width: float = PAD_WIDTH
    centre_weight: float = 0.5  # prefer grasps near the object's visible centroid (less torque on lift)


class AntipodalPolicy(Policy):
    """Analytic baseline: best image-space antipodal grasp on the object masks.

    Each candidate pixel is tried at the 8 distinct closing lines (φ and φ + π are the same grasp
    for a symmetric gripper; the reported bin is picked at random of the two). A candidate is
    rejected when the object is wider than the opening there (or so thin that the closed gap would
    read as empty); its centre snaps to the midpoint of the two contacts, where the fingers will
    actually centre it. The gripper stops its fingertips 5 cm under the highest point of the strip
    they sweep (:func:`fingertip_height`), so what the fingers close on is the part of the object
    that stands above that stop: a pixel seen there is checked on that part's outline (an upright
    bowl's rim, a mug's wall and handle), not on the whole silhouette. Quality = cos of the worse
    contact angle, checked on the grasp line and on both pad edges (a pad that only grazes a tip
    does not hold); minus a penalty for leaving the centroid, minus 1 when a finger would come
    down on something standing above the fingertips' stop (another object, or the object's own
    rim), minus 1 when a contact lies out of the fingers' reach: a contact whose seen surface
    lies below the stop (the head of a hammer standing on it, seen past its handle; a low object
    beside a tall one) would be closed above. Pixel sizes are scaled by the seen depth: under
    the perspective camera the top of a tall object looks larger than its footprint.
    """

    name = "antipodal"

    def __init__(self, seed: int | list[int] = 0, config: AntipodalConfig = AntipodalConfig()):
        super().__init__(seed)
        self.config = config

    def plan(self, obs: PolicyObservation) -> GraspPlan | None:
        found = self.candidates(obs)
        if not found:
            vs, us = np.nonzero(obs.mask)
            return self._fallback(us, vs) if len(us) else None
        best = max(found, key=lambda g: g.score)
        index = best.bin + N_ANGLES // 2 * int(self.rng.integers(2))
        return GraspPlan(best.u, best.v, angle_of_index(index), best.score,
                         {"quality": best.quality, "width_m": best.width_m, "finger_collision": best.collides,
                          "within_reach": best.reaches})

    def candidates(self, obs: PolicyObservation) -> list[AntipodalCandidate]:
        """The ``refine`` best-scoring grasps of the sampled ones, checked on both pad edges and for
        finger collisions; empty where nothing fits the opening (or nothing is in view)."""
        vs, us = np.nonzero(obs.mask)
        if not len(us):
            return []
        c = self.config
        camera_z = float(obs.camera.world_T_camera[2, 3])
        heights = obs.height_map()
        views: dict[str, tuple[MaskView, MaskView | None]] = {}
        picks = self.rng.choice(len(us), size=min(c.candidates, len(us)), replace=False)
        scored = []
        for k in picks:
            u, v = int(us[k]), int(vs[k])
            obj_id = obs.object_at(u, v)
            if obj_id not in views:
                views[obj_id] = object_views(obs.masks[obj_id], heights)
            whole, above = views[obj_id]
            view = above if above is not None and above.covers(u, v) else whole
            mpp = obs.metres_per_pixel * float(obs.depth[v, u]) / camera_z  # a tall object's top looks larger
            for i in range(N_ANGLES // 2):
                found = view.check(u, v, angle_of_index(i), c.max_opening / mpp, c.tol_deg)
                if found is not None and found[3] * mpp > c.min_width:
                    quality, cu, cv, width_px, contacts = found
                    scored.append((quality, cu, cv, i, view, width_px * mpp, mpp, contacts))
        scored.sort(key=lambda s: -s[0])
        found = []
        for quality, u, v, i, view, width_m, mpp, contacts in scored[:c.refine]:
            angle, opening_px = angle_of_index(i), c.max_opening / mpp
            for side in (-1, 1):  # the pad edges, a third of the pad width off the grasp line
                off = side * c.pad_width / 3 / mpp
                edge = view.check(u - math.sin(angle) * off, v + math.cos(angle) * off, angle, opening_px, c.tol_deg)
                quality = min(quality, edge[0] if edge else 0.0)
            tip, _ = fingertip_height(heights, obs.mask, u, v, angle, obs.metres_per_pixel)
            collides = bool(fingers_hit(obs.mask & (heights > tip), u, v, angle, opening_px,
                                         c.finger_thickness / mpp, c.pad_width / mpp)[0])
            reaches = within_reach(heights, obs.mask, u, v, contacts, tip)
            score = quality - c.centre_weight * view.off_centre(u, v) - (1.0 if collides else 0.0) \
                - (0.0 if reaches else 1.0)
            found.append(AntipodalCandidate(float(score), u, v, i, float(quality), float(width_m), collides,
                                            reaches))
        return found

    def _fallback(self, us, vs) -> GraspPlan:
        """Nothing fits the opening anywhere: try a random pixel rather than give up."""
        return self.random_grasp(us, vs, -1.0, {"fallback": True})


class AntipodalOraclePolicy(AntipodalPolicy):
    """The antipodal baseline on oracle perception (exact depth, the simulator's instance masks):
    what the planner would do with perfect sensing, beside what it does with the sensor."""

    name = "antipodal-oracle"
    oracle = True


@dataclass(frozen=True)
class AntipodalCandidate:
    """One refined antipodal grasp: centre (u, v), closing line ``bin`` (of the first 8; bin + 8 is
    the same line), antipodal ``quality``, the baseline's ``score`` (quality less its penalties)."""

    score: float
    u: int
    v: int
    bin: int
    quality: float
    width_m: float
    collides: bool
    reaches: bool = True  # both contacts see a surface no lower than where the fingertips stop



register_policy("antipodal", AntipodalPolicy, AntipodalConfig)
register_policy("antipodal-oracle", AntipodalOraclePolicy, AntipodalConfig)
