"""One collection trial → one :class:`mgdata.episode.records.Episode` (paper §III-B).

Corrective grasp strategy ("cgs"): pick a random object pixel p and angle φ, image I and mask C,
grasp. On success the fingers have turned the object toward an antipodal pose, so re-image
(I′, C′) and — as the authors' release does (``confirm=True``) — repeat the same grasp on the
corrected pose, keeping the positive only if it succeeds again (reason "unconfirmed" otherwise).
Random rule ("random", the No-CGS ablation): the pre-grasp image serves for both outcomes.

The episode holds pre = (I, C), post = (I′, C′) for a confirmed CGS positive and post = pre
otherwise, so ``Episode.sample()`` yields (φ, p, C′, I′; 1) or (φ, p, C, I; 0). After the trial
the object is dropped at a new random pose; its image is rendered lazily by the next trial.

In a pile (``obj=None``) the pixel is drawn on every object in play, masks are their union, and
the object under the pixel is the one tracked and listed first; a grasp counts whichever object
it lifts, as the clutter scenario does.

On-policy collection (``choose``): a policy picks the pixel and angle bin from the pre-grasp
view instead of the random draw — its own attempts, labelled by the same strategy, so
the data holds exactly the grasps the policy would make (and the ones it gets wrong). Its pixel
may lie off the mask: the segment is then labelled on the table, which is what it tried.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Callable

import numpy as np

from mgdata.errors import DataError
from mgdata.episode.records import N_ANGLES, Episode, Grasp, SceneObject, Trajectory, angle_of_index, index_of_angle

from mgrobot.sim.constants import COLLECTORS
from mgrobot.sim.layouts import Unplaceable, keep_in_view, min_visible, place_object

if TYPE_CHECKING:
    from mgrobot.sim.gripper import GraspOutcome, Gripper
    from mgrobot.sim.bodies import PlacedObject
    from mgrobot.sim.scene import GraspScene

__all__ = ["Chooser", "grasp_episode", "run_trial"]

#: An on-policy grasp choice: the scene as it stands before the grasp → (u, v, angle bin). Its
#: ``observe()`` is the trial's own pre-grasp view, cached: nothing moved since, so nothing re-renders.
Chooser = Callable[["GraspScene"], tuple[int, int, int]]


def _chain(first: Trajectory, second: Trajectory, offset_ns: int) -> Trajectory:
    return Trajectory(np.concatenate([first.t_ns, second.t_ns + offset_ns]),
                      np.concatenate([first.pose, second.pose]), np.concatenate([first.width, second.width]),
                      np.concatenate([first.object_pose, second.object_pose]))


def grasp_episode(scene: GraspScene, outcome: GraspOutcome, u: int, v: int, angle_index: int, angle: float, *,
                  objects: list[SceneObject], pre_rgb: np.ndarray, pre_mask: np.ndarray, post_rgb: np.ndarray,
                  post_mask: np.ndarray, episode_id: int, shard: str, seed: int, collector: str,
                  success: bool | None = None, reason: str | None = None, trajectory: Trajectory | None = None,
                  depth: np.ndarray | None = None, stamp_ns: int | None = None,
                  post_depth: np.ndarray | None = None) -> Episode:
    """The episode of a grasp at (u, v, angle) executed in ``scene``, for collection and evaluation alike.

    ``objects`` are the records taken before the grasp; ``outcome`` is what the gripper felt, and
    ``success``, ``reason`` and ``trajectory`` override it (a CGS positive that did not hold again).
    Camera, workspace, texture, lighting and the randomization values in force come from the scene.
    """
    return Episode(
        episode_id=episode_id, shard=shard, seed=seed, collector=collector,
        stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns, objects=objects, camera=scene.camera_record(),
        grasp=Grasp(u, v, angle_index, angle, outcome.world_point, outcome.approach_height, outcome.width,
                    outcome.success if success is None else success, outcome.reason if reason is None else reason),
        pre_rgb=pre_rgb, pre_mask=pre_mask, post_rgb=post_rgb, post_mask=post_mask, depth=depth,
        post_depth=post_depth, trajectory=outcome.trajectory if trajectory is None else trajectory,
        workspace_size=scene.config.workspace, texture_id=scene.config.texture_id,
        lighting_id=scene.config.lighting_id, randomization=dict(scene.appearance.randomization),
    )


def _tracked(scene: GraspScene, obs, mask: np.ndarray, u: int, v: int) -> PlacedObject:
    """The pile object under (u, v), or the one nearest to it where the pixel is on the table."""
    if mask[v, u]:
        return next(o for o in scene.objects if o.seg_id == obs.seg[v, u])
    vs, us = np.nonzero(mask)
    k = int(np.argmin((us - u) ** 2 + (vs - v) ** 2))
    return next(o for o in scene.objects if o.seg_id == obs.seg[vs[k], us[k]])


def run_trial(scene: GraspScene, gripper: Gripper, obj: PlacedObject | None, rng: np.random.Generator,
              collector: str = "cgs", confirm: bool = True, *, episode_id: int = 0, shard: str = "",
              seed: int = 0, continuous_angle: bool = False, with_depth: bool = False,
              stamp_ns: int | None = None, replace: bool = True, choose: Chooser | None = None) -> Episode:
    """Run one trial on ``obj`` (already in ``scene``; None: on the pile in play) and return its episode.

    ``continuous_angle`` draws φ uniformly in [0, 2π) instead of the 16 bins (the bin index is then
    the nearest one). ``with_depth``: the rendered depth of both views too, the pre-grasp one and
    the post view's (the corrected pose's, or the pre-grasp one again where there is none).
    ``replace`` drops the object at a new random pose afterwards. ``choose``
    picks the grasp instead of the random draw (module docstring). An object (or pile) that cannot be
    brought into view raises :class:`~mgrobot.sim.layouts.Unplaceable` before anything is grasped.
    """
    if collector not in COLLECTORS:
        raise DataError(f"collector {collector!r}: expected one of {', '.join(COLLECTORS)}")
    if obj is None:
        obs = scene.observe()
        pre_mask = obs.mask()
        if pre_mask.sum() < min_visible(scene):
            raise Unplaceable("pile trial: no object of the pile came to rest in view", "pile")
    else:
        obs, _ = keep_in_view(scene, obj, rng)
        pre_mask = obs.mask(obj)
    if choose is not None:
        u, v, index = choose(scene)
        if not (0 <= u < pre_mask.shape[1] and 0 <= v < pre_mask.shape[0] and 0 <= index < N_ANGLES):
            raise DataError(f"on-policy trial: the policy chose ({u}, {v}, bin {index}) outside the image or bins")
        angle = angle_of_index(index)
    else:
        vs, us = np.nonzero(pre_mask)
        k = int(rng.integers(len(us)))
        u, v = int(us[k]), int(vs[k])
        if continuous_angle:
            angle = float(rng.uniform(0.0, 2 * math.pi)) % (2 * math.pi)
            index = index_of_angle(angle)
        else:
            index = int(rng.integers(N_ANGLES))
            angle = angle_of_index(index)
    track = obj if obj is not None else _tracked(scene, obs, pre_mask, u, v)
    pre_objects = scene.records(first=track)

    first = gripper.execute_grasp(u, v, angle, track=track)
    success, reason, trajectory = first.success, first.reason, first.trajectory
    post_rgb, post_mask, post_depth = obs.rgb, pre_mask, obs.depth
    if collector == "cgs" and first.success:
        corrected = scene.observe()
        post_rgb, post_mask, post_depth = corrected.rgb, corrected.mask(obj), corrected.depth
        if confirm:
            again = gripper.execute_grasp(u, v, angle, track=track)
            dt_ns = int(round(scene.config.physics.timestep * 1e9))
            trajectory = _chain(trajectory, again.trajectory, first.steps * dt_ns)
            if not again.success:
                success, reason = False, "unconfirmed"

    episode = grasp_episode(scene, first, u, v, index, angle, objects=pre_objects, pre_rgb=obs.rgb,
                            pre_mask=pre_mask, post_rgb=post_rgb, post_mask=post_mask, episode_id=episode_id,
                            shard=shard, seed=seed, collector=collector, success=success, reason=reason,
                            trajectory=trajectory, depth=obs.depth if with_depth else None, stamp_ns=stamp_ns,
                            post_depth=post_depth if with_depth else None)
    if replace and obj is not None:
        place_object(scene, obj, rng)
    return episode
