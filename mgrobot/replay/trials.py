"""``metagrasp replay``: recorded trials rebuilt in 3D in Rerun, each beside its 2D episode view.

A trial's 3D world lives on the ``trial_time`` timeline: table, camera, the objects' meshes (those
the recording carries, else the embedded sets', by content hash: :mod:`mgrobot.replay.meshes`), the
aimed-at object following its recorded pose, and the gripper's palm and fingers following the
recorded trajectory and opening.
The policy's camera image carries the episode's mask and grasp, ``opening`` is the fingers' span
over time and ``affordance`` the policy's 16 maps. The blueprint (:func:`replay_blueprint`) gives
each trial a tab, so one trial at a time is in 3D, beside its 2D views.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Iterable

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from mgdata.errors import DataError
from mgdata.verbs.inspect import GREEN, RED, pixels_per_metre
from mgdata.episode.records import Episode

from mgrobot.replay.maps import check_maps, load_maps, maps_path, trial_key
from mgrobot.replay.meshes import RecordedMeshes, recorded_meshes, scene_meshes
from mgrobot.replay.rerun_log import CENTRE_COLOUR, OBJECT_CLASS, grasp_line, log_episode, mask_classes, recording
from mgrobot.replay.select import Selection, select
from mgrobot.sim.constants import MAX_OPENING

__all__ = ["TRIAL_TABS", "load_meshes", "load_trials", "log_trial_3d", "object_meshes", "object_models", "replay",
           "replay_blueprint", "trial_prefix"]

TRIAL_TABS = 10  # trials given a tab of their own; the rest stay in the recording's entity tree


def _quat_xyzw(pose7: np.ndarray) -> list[float]:
    w, x, y, z = pose7[3:7]
    return [float(x), float(y), float(z), float(w)]


def _transform(pose7: np.ndarray) -> rr.Transform3D:
    return rr.Transform3D(translation=pose7[:3], quaternion=rr.Quaternion(xyzw=_quat_xyzw(pose7)))


def log_trial_3d(rec: rr.RecordingStream, ep: Episode, meshes: dict[str, tuple[np.ndarray, np.ndarray, tuple]],
                 gripper=None, prefix: str = "world", maps: np.ndarray | None = None) -> None:
    """The trial in 3D over ``trial_time``: table, camera, object meshes and the moving gripper.

    ``meshes`` maps object id → (vertices, faces, rgba) in the object's frame; objects without a
    mesh are drawn as their pose axes. ``maps`` (16, 3, H, W) are the policy's affordance maps.
    """
    from scipy.spatial.transform import Rotation

    from mgrobot.sim.gripper import GripperConfig

    cfg = gripper or GripperConfig()
    half = ep.workspace_size / 2
    rec.log(f"{prefix}", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(f"{prefix}/table", rr.Boxes3D(centers=[[0, 0, -0.005]], half_sizes=[[half, half, 0.005]],
                                          colors=[(128, 128, 128)]), static=True)
    T = ep.camera.world_T_camera
    rec.log(f"{prefix}/camera", rr.Transform3D(translation=T[:3, 3], quaternion=rr.Quaternion(
        xyzw=Rotation.from_matrix(T[:3, :3]).as_quat())), static=True)
    rec.log(f"{prefix}/camera/image", rr.Pinhole(image_from_camera=ep.camera.K,
                                                 resolution=[ep.camera.width, ep.camera.height]), static=True)
    rec.log(f"{prefix}/camera/image", rr.Image(ep.pre_rgb), static=True)
    rec.log(f"{prefix}/camera/image/mask", mask_classes(), static=True)
    rec.log(f"{prefix}/camera/image/mask", rr.SegmentationImage(ep.pre_mask.astype(np.uint8) * OBJECT_CLASS),
            static=True)
    g = ep.grasp
    line = grasp_line(ep, MAX_OPENING / 2 * pixels_per_metre(ep))
    rec.log(f"{prefix}/camera/image/grasp", rr.LineStrips2D([line], colors=[GREEN if g.success else RED], radii=1.0),
            static=True)
    rec.log(f"{prefix}/camera/image/centre", rr.Points2D([[g.u, g.v]], colors=[CENTRE_COLOUR], radii=2.0), static=True)
    for k, obj in enumerate(ep.objects):
        path = f"{prefix}/objects/{obj.id}"
        if obj.id in meshes:
            v, f, rgba = meshes[obj.id]
            rec.log(f"{path}/mesh", rr.Mesh3D(vertex_positions=v, triangle_indices=f,
                                             albedo_factor=[int(255 * c) for c in rgba]), static=True)
        rec.log(path, _transform(obj.pose), static=True if k else False)
    traj = ep.trajectory
    target = f"{prefix}/objects/{ep.objects[0].id}"
    palm = np.array(cfg.palm_size) / 2
    finger = [cfg.finger_thickness / 2, cfg.pad_width / 2, cfg.finger_length / 2]
    for i, t in enumerate(traj.t_ns):
        rec.set_time("trial_time", duration=float(t) * 1e-9)
        rec.log(f"{prefix}/gripper", _transform(traj.pose[i]))
        w = float(traj.width[i]) / 2 + cfg.finger_thickness / 2
        rec.log(f"{prefix}/gripper/fingers", rr.Boxes3D(
            centers=[[w, 0, cfg.finger_length / 2], [-w, 0, cfg.finger_length / 2],
                     [0, 0, cfg.finger_length + palm[2]]],
            half_sizes=[finger, finger, palm], colors=[(220, 220, 230), (220, 220, 230), (80, 80, 85)]))
        if len(traj.object_pose):
            rec.log(target, _transform(traj.object_pose[i]))
    if len(traj.t_ns):
        rec.send_columns(f"{prefix}/opening", indexes=[rr.TimeColumn("trial_time", duration=traj.t_ns * 1e-9)],
                         columns=rr.Scalars.columns(scalars=np.asarray(traj.width, float)))
    if maps is not None:
        rec.set_time("trial_time", duration=0.0)
        for k in range(len(maps)):
            img = (np.clip(np.moveaxis(maps[k], 0, -1)[..., [1, 0, 2]], 0, 1) * 255).astype(np.uint8)
            rec.log(f"{prefix}/affordance/angle_{k:02d}", rr.Image(img))


def object_models(episodes: Iterable[Episode], recorded: RecordedMeshes | None = None) -> dict:
    """Instance id → a render-only :class:`mgrobot.sim.objects.ObjectModel` of each object's mesh
    (:func:`~mgrobot.replay.meshes.scene_meshes`: attached to the recording, else its embedded set's);
    a pile's repeated model ``<id>#k`` gets its own entry."""
    from mgrobot.sim.objects import ObjectModel

    episodes = list(episodes)
    meshes = scene_meshes(episodes, recorded)
    out = {}
    for o in (o for ep in episodes for o in ep.objects):
        m = meshes.get(o.mesh_hash)
        if m is not None and o.id not in out:
            corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float32)
            lo, hi = m.vertices.min(0), m.vertices.max(0)
            out[o.id] = ObjectModel(o.id, o.set, m.vertices, m.faces, (lo + corners * np.maximum(hi - lo, 1e-4),),
                                    0.1, m.color, m.scale, m.smooth, m.source, mesh_hash=m.key)
    return out


def object_meshes(episodes: Iterable[Episode],
                  recorded: RecordedMeshes | None = None) -> dict[str, tuple[np.ndarray, np.ndarray, tuple]]:
    """Instance id → (vertices, faces, rgba) of each object's mesh (as :func:`object_models`), for the 3D replay."""
    episodes = list(episodes)
    meshes = scene_meshes(episodes, recorded)
    return {o.id: (m.vertices, m.faces, m.color) for ep in episodes for o in ep.objects
            if (m := meshes.get(o.mesh_hash)) is not None}


def _files(run: str | Path) -> list[Path]:
    run = Path(run)
    files = sorted(run.glob("*.mcap")) if run.is_dir() else [run]
    if not files:
        raise DataError(f"{run}: no .mcap files to replay")
    return files


def load_trials(run: str | Path, limit: int,
                selection: Selection | None = None) -> tuple[list[Episode], dict[str, np.ndarray]]:
    """The first ``limit`` trials ``selection`` keeps of an MCAP file or a folder of them, and the maps
    recorded beside them."""
    from mgdata.formats import iter_episodes

    files = _files(run)
    episodes = list(itertools.islice(select(iter_episodes([str(f) for f in files]), selection), limit))
    images = {trial_key(ep): ep.pre_rgb.shape[:2] for ep in episodes}
    maps = {}
    for f in files:  # one file at a time, so that maps not fitting their trial name their file
        for key, m in load_maps([f]).items():
            if key in images:
                check_maps(maps_path(f), key, m, images[key])
            maps[key] = m
    return episodes, maps


def load_meshes(run: str | Path) -> RecordedMeshes:
    """The meshes the MCAP file ``run`` (or the files of a folder) carries; a corrupt one is a DataError."""
    return recorded_meshes(_files(run))


def trial_prefix(ep: Episode) -> str:
    """Where a trial's 3D world is logged: ``<shard>/trial_<id>``."""
    return f"{rr.escape_entity_path_part(ep.shard)}/trial_{ep.episode_id}"


_EYE = [0.29, -0.5, 0.48]  # the oblique view of the rendered frames: 0.75 m away, 40° up, 60° round


def _trial_tab(ep: Episode, maps: np.ndarray | None) -> rrb.Container:
    """The trial in 3D (its own subtree only, without the 2D maps and the plotted opening that a 3D
    view cannot place), beside the policy's view, the maps on the chosen angle and the opening."""
    p = trial_prefix(ep)
    side = [rrb.Spatial2DView(origin=f"{p}/camera/image", name="policy view")]
    if maps is not None:
        side.append(rrb.Tabs(*(rrb.Spatial2DView(origin=f"{p}/affordance/angle_{k:02d}", name=f"angle {k}")
                               for k in range(len(maps))), active_tab=ep.grasp.angle_index))
    side.append(rrb.TimeSeriesView(origin=f"{p}/opening", name="gripper opening (m)"))
    outcome = "success" if ep.grasp.success else ep.grasp.reason
    return rrb.Horizontal(
        rrb.Spatial3DView(origin=p, name=f"{ep.shard} trial {ep.episode_id} 3D",
                          contents=["+ $origin/**", "- $origin/affordance/**", "- $origin/opening"],
                          eye_controls=rrb.EyeControls3D(position=_EYE, look_target=[0, 0, 0.05], eye_up=[0, 0, 1])),
        rrb.Vertical(*side), column_shares=[3, 2], name=f"trial {ep.episode_id} · {outcome}")


def replay_blueprint(episodes: list[Episode], maps: dict[str, np.ndarray] | None = None) -> rrb.Blueprint:
    """One tab per trial (the first :data:`TRIAL_TABS`), played on ``trial_time``."""
    return rrb.Blueprint(rrb.Tabs(*(_trial_tab(ep, (maps or {}).get(trial_key(ep))) for ep in episodes[:TRIAL_TABS])),
                         rrb.TimePanel(timeline="trial_time"), collapse_panels=False)


def replay(episodes: list[Episode], save: str | None = None, maps: dict[str, np.ndarray] | None = None,
           meshes: RecordedMeshes | None = None, connect: str | None = None) -> int:
    """Each trial in 3D, one after another (entity prefix ``<shard>/trial_<id>``), plus its 2D images.

    ``maps`` maps :func:`~mgrobot.replay.maps.trial_key` → the policy's (16, 3, H, W) affordance
    maps for that trial; ``meshes`` are the recording's own (:func:`load_meshes`), drawn in
    preference to the embedded sets'. The sink is ``save`` (.rrd), the viewer at the gRPC URL
    ``connect``, or a spawned viewer.
    """
    if not episodes:
        raise DataError("no trials to replay")
    meshes = object_meshes(episodes, meshes)
    with recording("replay", save, replay_blueprint(episodes, maps), connect) as rec:
        for step, ep in enumerate(episodes):
            rec.reset_time()  # the episode's 2D view carries no time of the trial before it
            log_episode(rec, ep, step)
            log_trial_3d(rec, ep, meshes, prefix=trial_prefix(ep),
                         maps=None if maps is None else maps.get(trial_key(ep)))
    return len(episodes)
