"""Recorded trials rendered back to pictures: ``metagrasp replay RUN --frames DIR``.

The same replay as the Rerun recording — the objects (the meshes the recording carries) at their
recorded poses, the aimed-at one following its recorded trajectory, the gripper's palm and fingers
following the recorded pose and opening — but rendered by SAPIEN from an oblique camera into one
PNG per trial: the policy's view with the planned grasp (and its affordance map, when the
evaluation kept the maps), then frames spread over the trial with their times. Nothing is
simulated: the picture shows what was recorded, so it is the check that a recording holds a trial
faithfully enough to watch it again.
"""

from __future__ import annotations

import math
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator
from urllib.parse import quote

import cv2
import numpy as np

from mgdata.files.atomic import atomic_path, temporary_name
from mgdata.errors import DataError
from mgdata.verbs.inspect import draw_grasp, pixels_per_metre
from mgdata.files.atomic import write_png
from mgdata.episode.records import Episode

from mgrobot.replay.maps import trial_key
from mgrobot.sim.constants import MAX_OPENING

__all__ = ["TILE", "TrialRenderer", "frame_stem", "policy_view", "trial_picture", "write_frames"]

TILE = 256  # px: side of each tile of the picture


def _look_at(eye, target) -> tuple[list[float], list[float]]:
    """SAPIEN pose (position, wxyz quaternion) of a camera at ``eye`` looking at ``target``, z up.
    A SAPIEN camera looks along its +x, with +y to its left and +z up."""
    from scipy.spatial.transform import Rotation

    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    left = np.cross([0.0, 0.0, 1.0], forward)
    left /= np.linalg.norm(left)
    up = np.cross(forward, left)
    x, y, z, w = Rotation.from_matrix(np.stack([forward, left, up], axis=1)).as_quat()
    return list(map(float, eye)), [float(w), float(x), float(y), float(z)]


class TrialRenderer:
    """One render-only SAPIEN scene (table, light, an oblique camera) reused for every trial; each
    trial's domain randomization (table texture and tint, light, object colours) is put back into it."""

    def __init__(self, texture_id: str = "grey", lighting_id: str = "default", size: int = TILE,
                 elevation_deg: float = 40.0, azimuth_deg: float = -60.0, distance: float = 0.75):
        import sapien

        from mgrobot.sim.gripper import GripperConfig
        from mgrobot.sim.scene import GraspScene, SceneConfig

        self.scene = GraspScene(SceneConfig(image_size=64, texture_id=texture_id, lighting_id=lighting_id))
        sim = self.scene.sim
        self.camera = sim.add_camera("replay", size, size, math.radians(45.0), 0.05, 3.0)
        el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
        eye = [distance * math.cos(el) * math.cos(az), distance * math.cos(el) * math.sin(az), distance * math.sin(el)]
        self.camera.entity.set_pose(sapien.Pose(*_look_at(eye, [0.0, 0.0, 0.05])))
        self.cfg = cfg = GripperConfig()
        grey, dark = sapien.render.RenderMaterial(base_color=[0.86, 0.86, 0.9, 1]), \
            sapien.render.RenderMaterial(base_color=[0.3, 0.3, 0.32, 1])
        self.palm = self._box(np.array(cfg.palm_size) / 2, dark, "replay_palm")
        finger = [cfg.finger_thickness / 2, cfg.pad_width / 2, cfg.finger_length / 2]
        self.fingers = [self._box(finger, grey, f"replay_finger_{k}") for k in range(2)]

    def _box(self, half, material, name: str):
        builder = self.scene.sim.create_actor_builder()
        builder.add_box_visual(half_size=list(map(float, half)), material=material)
        return builder.build_kinematic(name)

    def _pose_gripper(self, pose7: np.ndarray, width: float) -> None:
        """Palm and fingers where :func:`mgrobot.replay.trials.log_trial_3d` draws them, in the recorded frame."""
        import sapien

        c = self.cfg
        frame = sapien.Pose(pose7[:3], pose7[3:7])
        self.palm.set_pose(frame * sapien.Pose([0, 0, c.finger_length + c.palm_size[2] / 2]))
        w = width / 2 + c.finger_thickness / 2
        for side, finger in zip((1, -1), self.fingers):
            finger.set_pose(frame * sapien.Pose([side * w, 0, c.finger_length / 2]))

    def frames(self, ep: Episode, models: dict, times: list[int]) -> list[np.ndarray]:
        """RGB frames of ``ep`` at trajectory sample indices ``times``."""
        import sapien

        from mgrobot.sim.layouts import clear
        from mgrobot.sim.randomize import apply

        scene = self.scene
        clear(scene)
        placed = []
        for rec in ep.objects:
            if rec.id not in models:
                continue
            obj = scene.add_object(models[rec.id])
            obj.body.kinematic = True
            obj.entity.set_pose(sapien.Pose(rec.pose[:3], rec.pose[3:7]))
            placed.append((rec.id, obj))
        apply(scene, ep.randomization)  # the trial's table, light and object colours, as its camera saw them
        target = placed[0][1] if placed and placed[0][0] == ep.objects[0].id else None
        traj = ep.trajectory
        out = []
        for i in times:
            self._pose_gripper(traj.pose[i], float(traj.width[i]))
            if target is not None and len(traj.object_pose):
                q = traj.object_pose[i]
                target.entity.set_pose(sapien.Pose(q[:3], q[3:7]))
            scene.sim.update_render()
            self.camera.take_picture()
            rgb = self.camera.get_picture("Color")[..., :3]
            out.append((np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8))
        return out


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    tile = tile.copy()
    cv2.rectangle(tile, (0, 0), (tile.shape[1], 16), (0, 0, 0), -1)
    cv2.putText(tile, text, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def policy_view(ep: Episode, size: int = TILE) -> np.ndarray:
    """The pre-grasp camera image with the planned grasp drawn as the contact sheet draws it
    (closing line at the open width, to scale), enlarged to ``size``."""
    g = ep.grasp
    img = draw_grasp(ep.pre_rgb, g.u, g.v, g.angle, int(g.success), half_width=MAX_OPENING / 2 * pixels_per_metre(ep))
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST)


def trial_picture(ep: Episode, renderer: TrialRenderer, models: dict, maps: np.ndarray | None = None,
                  n_frames: int = 7, cols: int = 3) -> np.ndarray:
    """One trial as a grid of tiles: policy view (+ affordance map) then ``n_frames`` replayed frames."""
    n = len(ep.trajectory.t_ns)
    if n == 0:
        raise DataError(f"trial {ep.shard}/{ep.episode_id}: no trajectory was recorded")
    times = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n_frames, n))})
    outcome = "success" if ep.grasp.success else ep.grasp.reason
    tiles = [_label(policy_view(ep), f"{ep.objects[0].id} · {outcome}")]
    if maps is not None:
        from mgmodel.infer import draw_affordance

        k = ep.grasp.angle_index
        drawn = draw_affordance(ep.pre_rgb, maps[k], (ep.grasp.u, ep.grasp.v, ep.grasp.angle))
        tiles.append(_label(cv2.resize(drawn, (TILE, TILE), interpolation=cv2.INTER_NEAREST),
                            f"affordance, angle bin {k}"))
    for i, frame in zip(times, renderer.frames(ep, models, times)):
        if frame.shape[:2] != (TILE, TILE):
            frame = cv2.resize(frame, (TILE, TILE), interpolation=cv2.INTER_AREA)
        tiles.append(_label(frame, f"t = {ep.trajectory.t_ns[i] * 1e-9:.2f} s"))
    rows = -(-len(tiles) // cols)
    sheet = np.full((rows * (TILE + 4), cols * (TILE + 4), 3), 255, np.uint8)
    for j, tile in enumerate(tiles):
        r, c = divmod(j, cols)
        sheet[r * (TILE + 4) + 2:r * (TILE + 4) + 2 + TILE, c * (TILE + 4) + 2:c * (TILE + 4) + 2 + TILE] = tile
    return sheet


def frame_stem(ep: Episode) -> str:
    """``<shard>_trial_<id>``, the shard quoted so that a set named by its path (``a/meshes``) stays one file name."""
    return f"{quote(ep.shard, safe='')}_trial_{ep.episode_id}"


def write_frames(episodes: list[Episode], out_dir: str | Path, maps: dict[str, np.ndarray] | None = None,
                 n_frames: int = 7, meshes=None) -> list[Path]:
    """One PNG per trial in ``out_dir`` (:func:`frame_stem`), all or none; returns the paths written.

    ``meshes`` (:class:`~mgrobot.replay.meshes.RecordedMeshes`) are the recording's own, drawn in
    preference to the embedded sets'."""
    from mgrobot.replay.trials import object_models

    if not episodes:
        raise DataError("no trials to render")
    models = object_models(episodes, meshes)  # before the folder: a damaged recording leaves nothing behind
    out = Path(out_dir)
    renderers: dict[tuple[str, str], TrialRenderer] = {}
    names = []
    with _staged(out) as stage:
        for ep in episodes:
            key = (ep.texture_id, ep.lighting_id)
            if key not in renderers:
                renderers[key] = TrialRenderer(*key)
            picture = trial_picture(ep, renderers[key], models, (maps or {}).get(trial_key(ep)), n_frames)
            names.append(f"{frame_stem(ep)}.png")
            write_png(stage / names[-1], picture)
    return [out / name for name in names]


@contextmanager
def _staged(out: Path) -> Iterator[Path]:
    """A folder to write the pictures into, moved into ``out`` once all are written: a failure (a full disk,
    a bad trial, Ctrl-C) leaves ``out`` as it was. A new ``out`` is the staging folder renamed; in an
    existing one the pictures are renamed one by one from a staging folder inside it (its other files stay)."""
    if not out.exists():
        with atomic_path(out) as stage:
            stage.mkdir()
            yield stage
        return
    stage = temporary_name(out / "frames")
    stage.mkdir()
    try:
        yield stage
        for picture in sorted(stage.iterdir()):
            os.replace(picture, out / picture.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
