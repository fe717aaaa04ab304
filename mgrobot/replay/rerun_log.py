"""Rerun recordings of datasets and trials: `metagrasp view` and `metagrasp replay`.

A dataset view puts one episode per step on the ``episode`` timeline: pre/post images, their
masks as segmentation images, the grasp (closing line and centre) and the label. A trial replay
adds the 3D world on a ``trial_time`` timeline: table, camera, the object's mesh following its
recorded pose, and the gripper's palm and fingers following the recorded trajectory and opening.
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np
import rerun as rr

from mgdata.errors import DataError
from mgdata.records import Episode

GREEN, RED, YELLOW = (40, 200, 40), (220, 40, 40), (250, 220, 0)
OBJECT_CLASS = 1


def _grasp_line(ep: Episode, half: float) -> np.ndarray:
    g = ep.grasp
    d = np.array([math.cos(g.angle), math.sin(g.angle)]) * half
    c = np.array([g.u, g.v], float)
    return np.stack([c - d, c + d])


def log_episode(rec: rr.RecordingStream, ep: Episode, step: int, prefix: str = "") -> None:
    """One episode at ``step`` of the ``episode`` timeline (2D: images, masks, grasp, label)."""
    rec.set_time("episode", sequence=step)
    color = GREEN if ep.grasp.success else RED
    half = 0.085 / ep.workspace_size * ep.camera.width / 2  # the open fingers' span, roughly, in pixels
    for stage, rgb, mask in (("pre", ep.pre_rgb, ep.pre_mask), ("post", ep.post_rgb, ep.post_mask)):
        rec.log(f"{prefix}{stage}/rgb", rr.Image(rgb))
        rec.log(f"{prefix}{stage}/rgb/mask", rr.SegmentationImage(mask.astype(np.uint8) * OBJECT_CLASS))
        rec.log(f"{prefix}{stage}/rgb/grasp", rr.LineStrips2D([_grasp_line(ep, half)], colors=[color], radii=1.0))
        rec.log(f"{prefix}{stage}/rgb/centre", rr.Points2D([[ep.grasp.u, ep.grasp.v]], colors=[YELLOW], radii=2.0))
    if ep.depth is not None:
        rec.log(f"{prefix}pre/depth", rr.DepthImage(ep.depth, meter=1.0))
    g = ep.grasp
    rec.log(f"{prefix}episode", rr.AnyValues(episode_id=ep.episode_id, label=ep.label, object_id=ep.objects[0].id,
                                              reason=g.reason, angle_index=g.angle_index, collector=ep.collector,
                                              shard=ep.shard))
    rec.log(f"{prefix}episode/summary", rr.TextDocument(
        f"episode {ep.episode_id} · {ep.objects[0].id} · {'success' if g.success else g.reason} · "
        f"pixel ({g.u}, {g.v}) · angle {math.degrees(g.angle):.1f}° (bin {g.angle_index}) · width {g.width * 1000:.1f} mm"))


def _setup(rec: rr.RecordingStream) -> None:
    """Mask classes: the table transparent, the object a translucent blue over the image."""
    classes = rr.AnnotationContext([(0, "table", (0, 0, 0, 0)), (OBJECT_CLASS, "object", (60, 140, 255, 110))])
    for stage in ("pre", "post"):
        rec.log(f"{stage}/rgb/mask", classes, static=True)


def open_recording(name: str, save: str | None) -> rr.RecordingStream:
    """A recording that streams to ``save`` (.rrd) or to a spawned viewer."""
    rec = rr.RecordingStream(f"metagrasp_{name}")
    if save:
        rec.save(save)
    else:
        try:
            rec.spawn()
        except Exception as e:  # no display / no viewer binary
            raise DataError(f"cannot start the Rerun viewer ({type(e).__name__}); use --save out.rrd") from None
    _setup(rec)
    return rec


def view(episodes: Iterable[Episode], save: str | None = None, limit: int | None = None) -> int:
    """Log episodes one per timeline step; returns how many."""
    rec = open_recording("view", save)
    n = 0
    for n, ep in enumerate(episodes, 1):
        log_episode(rec, ep, n - 1)
        if limit and n >= limit:
            break
    rec.flush()
    rec.disconnect()
    return n


def _quat_xyzw(pose7: np.ndarray) -> list[float]:
    w, x, y, z = pose7[3:7]
    return [float(x), float(y), float(z), float(w)]


def log_trial_3d(rec: rr.RecordingStream, ep: Episode, meshes: dict[str, tuple[np.ndarray, np.ndarray, tuple]],
                 gripper=None, prefix: str = "world", maps: np.ndarray | None = None) -> None:
    """The trial in 3D over ``trial_time``: table, camera, object meshes and the moving gripper.

    ``meshes`` maps object id → (vertices, faces, rgba) in the object's frame; objects without a
    mesh are drawn as their pose axes. ``maps`` (16, 3, H, W) are the policy's affordance maps.
    """
    from mgrobot.sim.gripper import GripperConfig

    cfg = gripper or GripperConfig()
    half = ep.workspace_size / 2
    rec.log(f"{prefix}", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(f"{prefix}/table", rr.Boxes3D(centers=[[0, 0, -0.005]], half_sizes=[[half, half, 0.005]],
                                          colors=[(128, 128, 128)]), static=True)
    T = ep.camera.world_T_camera
    from scipy.spatial.transform import Rotation

    rec.log(f"{prefix}/camera", rr.Transform3D(translation=T[:3, 3], quaternion=rr.Quaternion(
        xyzw=Rotation.from_matrix(T[:3, :3]).as_quat())), static=True)
    rec.log(f"{prefix}/camera/image", rr.Pinhole(image_from_camera=ep.camera.K,
                                                 resolution=[ep.camera.width, ep.camera.height]), static=True)
    rec.log(f"{prefix}/camera/image", rr.Image(ep.pre_rgb), static=True)
    for k, obj in enumerate(ep.objects):
        path = f"{prefix}/objects/{obj.id}"
        if obj.id in meshes:
            v, f, rgba = meshes[obj.id]
            rec.log(f"{path}/mesh", rr.Mesh3D(vertex_positions=v, triangle_indices=f,
                                             albedo_factor=[int(255 * c) for c in rgba]), static=True)
        rec.log(path, rr.Transform3D(translation=obj.pose[:3], quaternion=rr.Quaternion(xyzw=_quat_xyzw(obj.pose))),
                static=True if k else False)
    traj = ep.trajectory
    target = f"{prefix}/objects/{ep.objects[0].id}"
    palm = np.array(cfg.palm_size) / 2
    finger = [cfg.finger_thickness / 2, cfg.pad_width / 2, cfg.finger_length / 2]
    for i, t in enumerate(traj.t_ns):
        rec.set_time("trial_time", duration=float(t) * 1e-9)
        p = traj.pose[i]
        rec.log(f"{prefix}/gripper", rr.Transform3D(translation=p[:3], quaternion=rr.Quaternion(xyzw=_quat_xyzw(p))))
        w = float(traj.width[i]) / 2 + cfg.finger_thickness / 2
        rec.log(f"{prefix}/gripper/fingers", rr.Boxes3D(
            centers=[[w, 0, cfg.finger_length / 2], [-w, 0, cfg.finger_length / 2],
                     [0, 0, cfg.finger_length + palm[2]]],
            half_sizes=[finger, finger, palm], colors=[(220, 220, 230), (220, 220, 230), (80, 80, 85)]))
        if len(traj.object_pose):
            q = traj.object_pose[i]
            rec.log(target, rr.Transform3D(translation=q[:3], quaternion=rr.Quaternion(xyzw=_quat_xyzw(q))))
    if maps is not None:
        rec.set_time("trial_time", duration=0.0)
        for k in range(len(maps)):
            img = (np.clip(np.moveaxis(maps[k], 0, -1)[..., [1, 0, 2]], 0, 1) * 255).astype(np.uint8)
            rec.log(f"{prefix}/affordance/angle_{k:02d}", rr.Image(img))


def object_models(episodes: Iterable[Episode]) -> dict:
    """Instance id → :class:`mgrobot.sim.objects.ObjectModel` of the embedded sets the episodes name,
    checked against their content hashes (a pile's repeated model ``<id>#k`` gets its own entry)."""
    import dataclasses

    from mgrobot.sim.layouts import base_id
    from mgrobot.sim.objects import object_set

    wanted = {(o.set, o.id): o.mesh_hash for ep in episodes for o in ep.objects}
    out = {}
    for set_name in {s for s, _ in wanted}:
        try:
            models = {m.id: m for m in object_set(set_name)}
        except (DataError, KeyError, ValueError):
            continue  # a mesh folder or synthetic set: drawn as axes
        for (s, oid), digest in wanted.items():
            m = models.get(base_id(oid)) if s == set_name else None
            if m is not None and m.mesh_hash == digest:
                out[oid] = m if m.id == oid else dataclasses.replace(m, id=oid)
    return out


def object_meshes(episodes: Iterable[Episode]) -> dict[str, tuple[np.ndarray, np.ndarray, tuple]]:
    """Meshes (vertices, faces, rgba) of :func:`object_models`, for the 3D replay."""
    return {oid: (m.vertices, m.faces, m.color) for oid, m in object_models(episodes).items()}


def trial_key(ep: Episode) -> str:
    """A trial's name: evaluation ids restart for each policy, scenario and set (its shard)."""
    return f"{ep.shard}/{ep.episode_id}"


def replay(episodes: list[Episode], save: str | None = None, maps: dict[str, np.ndarray] | None = None) -> int:
    """Each trial in 3D, one after another (entity prefix ``<shard>/trial_<id>``), plus its 2D images.

    ``maps`` maps :func:`trial_key` → the policy's (16, 3, H, W) affordance maps for that trial.
    """
    if not episodes:
        raise DataError("no trials to replay")
    rec = open_recording("replay", save)
    meshes = object_meshes(episodes)
    for step, ep in enumerate(episodes):
        log_episode(rec, ep, step)
        log_trial_3d(rec, ep, meshes, prefix=f"{rr.escape_entity_path_part(ep.shard)}/trial_{ep.episode_id}",
                     maps=None if maps is None else maps.get(trial_key(ep)))
    rec.flush()
    rec.disconnect()
    return len(episodes)
