"""A picture of an object set: every object rendered by SAPIEN, one labelled tile each.

What a generated set holds is only believable when looked at. The objects stand on one table in
one scene, on a grid far enough apart that no two meet; a single oblique camera is moved over each
in turn and framed to its size (the tile's caption gives the size, since the framing does not).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import sapien
import sapien.render as render
from scipy.spatial.transform import Rotation

from mgdata.files.atomic import write_png

from mgrobot.sim.bodies import render_body
from mgrobot.sim.objects import ObjectModel

__all__ = ["SPACING", "gallery", "write_gallery"]

SPACING = 0.5  # m between grid cells: more than the largest generated object (0.28 m) plus a camera's margin
_FOVY = math.radians(35.0)
_ELEVATION = math.radians(50.0)
_CAPTION = 30  # px of caption strip under each tile


def gallery(models: Sequence[ObjectModel], tile: int = 192, columns: int | None = None) -> np.ndarray:
    """RGB uint8 picture of ``models`` (in order, row by row), each rendered in a ``tile``² cell."""
    models = list(models)
    if not models:
        raise ValueError("gallery: no objects to draw")
    columns = columns or math.ceil(math.sqrt(len(models)))
    render.set_camera_shader_dir("minimal")
    scene = sapien.Scene()
    scene.set_ambient_light([0.45, 0.45, 0.45])
    scene.add_directional_light([0.3, 0.4, -1.0], [0.8, 0.8, 0.8], shadow=False)
    rows = math.ceil(len(models) / columns)
    ground = sapien.Entity()
    ground.add_component(render_body(*_ground(columns, rows), (0.82, 0.82, 0.8, 1.0), smooth=True))
    scene.add_entity(ground)
    centres = []
    for i, model in enumerate(models):
        entity = sapien.Entity()
        entity.name = model.id
        rot = Rotation.from_quat(np.roll(model.rest_quat, -1))
        pts = rot.apply(model.vertices)
        lo, hi = pts.min(0), pts.max(0)
        cell = np.array([(i % columns) * SPACING, -(i // columns) * SPACING, 0.0])
        entity.add_component(render_body(model.vertices, model.faces, model.color, model.smooth))
        entity.set_pose(sapien.Pose(cell - [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]],
                                    np.roll(rot.as_quat(), 1)))
        scene.add_entity(entity)
        centres.append((cell + [0, 0, (hi[2] - lo[2]) / 2], float(np.linalg.norm(hi - lo)) / 2))
    camera = scene.add_camera("gallery", tile, tile, _FOVY, 0.01, 10.0)
    sheet = np.full((rows * (tile + _CAPTION), columns * tile, 3), 255, np.uint8)
    for i, (model, (target, radius)) in enumerate(zip(models, centres)):
        distance = max(radius, 0.01) / math.sin(_FOVY / 2) * 1.05
        eye = target + distance * np.array([0.0, -math.cos(_ELEVATION), math.sin(_ELEVATION)])
        camera.entity.set_pose(_look_at(eye, target))
        scene.update_render()
        camera.take_picture()
        rgb = (np.clip(camera.get_picture("Color")[..., :3], 0, 1) * 255 + 0.5).astype(np.uint8)
        r, c = divmod(i, columns)
        y, x = r * (tile + _CAPTION), c * tile
        sheet[y:y + tile, x:x + tile] = rgb
        _caption(sheet[y + tile:y + tile + _CAPTION, x:x + tile], model)
    cv2.rectangle(sheet, (0, 0), (sheet.shape[1] - 1, sheet.shape[0] - 1), (200, 200, 200), 1)
    return sheet


def write_gallery(path: str | Path, models: Sequence[ObjectModel], **kwargs) -> Path:
    """:func:`gallery` written to ``path`` (encoded in memory, renamed into place)."""
    write_png(path, gallery(models, **kwargs))
    return Path(path)


def _caption(strip: np.ndarray, model: ObjectModel) -> None:
    name = model.id.removeprefix(f"{model.set}-")
    e = model.extents * 100
    size = f"{e[0]:.0f}x{e[1]:.0f}x{e[2]:.1f} cm {model.mass * 1000:.0f} g"
    for k, text in enumerate((name, size)):
        scale = min(0.38, 0.38 * strip.shape[1] / max(1, 7.2 * len(text)))
        cv2.putText(strip, text, (4, 12 + 13 * k), cv2.FONT_HERSHEY_SIMPLEX, scale, (40, 40, 40), 1, cv2.LINE_AA)


def _ground(columns: int, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """An upward-facing quad under the whole grid, a cell wider on every side, just below z = 0."""
    x0, x1, y0, y1 = -SPACING, columns * SPACING, SPACING, -rows * SPACING
    z = -5e-4
    return np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]), np.array([[0, 2, 1], [0, 3, 2]])


def _look_at(eye: np.ndarray, target: np.ndarray) -> sapien.Pose:
    """A SAPIEN camera pose (it looks along its +x with +z up) at ``eye`` looking at ``target``."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    left = np.cross([0.0, 0.0, 1.0], forward)
    left /= np.linalg.norm(left)
    up = np.cross(forward, left)
    q = Rotation.from_matrix(np.c_[forward, left, up]).as_quat()
    return sapien.Pose(eye, np.roll(q, 1))
