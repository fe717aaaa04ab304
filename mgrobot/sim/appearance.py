"""How the grasp scene looks, and what domain randomization changes of it (:mod:`mgrobot.sim.randomize`).

The workspace texture and tint, object colours, the light, the camera's pose jitter and pixel
noise, each set without a scene rebuild, and :meth:`Appearance.reset` back to the configured
scene bit for bit. Physics and geometry are the scene's; this module only changes pictures (and,
for the camera pose, which pictures are taken).
"""

from __future__ import annotations

import functools
import math
import zlib
from typing import Callable

import numpy as np
import sapien
import sapien.render as render
from scipy.spatial.transform import Rotation

from mgdata.errors import DataError

from mgrobot.sim.bodies import PlacedObject
from mgrobot.sim.camera import TOP_DOWN
from mgrobot.sim.config import SceneConfig
from mgrobot.sim.constants import TEXTURES

__all__ = ["LIGHTS", "TEXTURE_CACHE", "Appearance", "table_material", "workspace_texture"]

TEXTURE_CACHE = 512  # uploaded table textures a scene keeps (64 kB each at 128²)
#: lighting_id → (ambient RGB, directional light direction, its colour)
LIGHTS = {"default": ([0.45, 0.45, 0.45], [0.3, 0.2, -1.0], [0.75, 0.75, 0.75]),
          "dim": ([0.25, 0.25, 0.25], [-0.4, 0.3, -1.0], [0.5, 0.5, 0.5])}


def workspace_texture(texture_id: str, size: int = 256) -> np.ndarray | None:
    """Procedural workspace textures (RGBA uint8), seeded: 'grey' (None) is the paper's plain workspace."""
    rng = np.random.default_rng(zlib.crc32(texture_id.encode()))
    y, x = np.mgrid[0:size, 0:size] / size
    if texture_id == "grey":
        return None
    if texture_id == "checker":
        g = ((x * 8).astype(int) + (y * 8).astype(int)) % 2
        rgb = np.where(g[..., None], [150, 150, 155], [95, 95, 100])
    elif texture_id == "wood":
        grain = np.sin((x * 40 + 3 * np.sin(y * 6)) * math.pi) * 0.5 + 0.5
        rgb = np.stack([130 + 50 * grain, 90 + 35 * grain, 55 + 20 * grain], -1)
    elif texture_id == "speckle":
        rgb = np.repeat(120 + rng.normal(0, 25, (size, size, 1)), 3, -1)
    elif texture_id == "cloth":
        weave = (np.sin(x * 160) * np.sin(y * 160)) * 20
        rgb = np.stack([60 + weave, 80 + weave, 130 + weave], -1) + rng.normal(0, 6, (size, size, 3))
    else:
        raise DataError(f"texture_id {texture_id!r}: choose one of {', '.join(TEXTURES)}")
    rgba = np.concatenate([np.clip(rgb, 0, 255), np.full((size, size, 1), 255)], -1)
    return rgba.astype(np.uint8)


def table_material(tex: np.ndarray | None) -> render.RenderMaterial:
    """The workspace's render material as configured: plain grey, or white under ``tex``
    (a :func:`workspace_texture`)."""
    material = render.RenderMaterial(base_color=[0.5, 0.5, 0.5, 1.0] if tex is None else [1.0] * 4, roughness=0.9)
    if tex is not None:
        material.set_base_color_texture(render.RenderTexture2D(tex, "R8G8B8A8Unorm"))
    return material


def _tinted(texture: np.ndarray, tint) -> np.ndarray:
    """An RGBA uint8 texture with its colour channels multiplied by ``tint`` (RGB in [0, 1])."""
    out = texture.copy()
    out[..., :3] = np.clip(texture[..., :3] * np.asarray(tint, np.float32)[:3] + 0.5, 0, 255)
    return out


@functools.lru_cache(maxsize=4)
def _noise_bank(n: int) -> np.ndarray:
    """``n`` samples of 16·N(0, 1) as int8, the same in every process (:meth:`Appearance.set_noise`)."""
    bank = np.random.default_rng(0).standard_normal(n, dtype=np.float32) * 16
    return np.clip(np.rint(bank), -127, 127).astype(np.int8)


class Appearance:
    """The looks of one grasp scene (:class:`mgrobot.sim.scene.GraspScene` makes it, and it adds the light).

    ``table`` is the workspace's material (:func:`table_material`); ``aim_camera`` puts the scene's
    camera at a pose and ``changed`` tells the scene its next picture must be rendered afresh.
    ``randomization`` is the record :func:`mgrobot.sim.randomize.apply` last put in (an episode
    stores it); ``{"profile": "none"}`` while the scene looks as configured.
    """

    def __init__(self, sim: sapien.Scene, config: SceneConfig, table: render.RenderMaterial,
                 aim_camera: Callable[[sapien.Pose], None], changed: Callable[[], None]):
        self.sim, self.config, self.table = sim, config, table
        self._aim_camera, self._touch = aim_camera, changed
        self._table_base = (table.base_color_texture, list(table.base_color))
        ambient, direction, colour = LIGHTS[config.lighting_id]
        sim.set_ambient_light(ambient)
        self.light = sim.add_directional_light(direction, colour, shadow=False)
        self._light_base = (ambient, self.light.entity_pose, list(colour))
        self.randomization: dict = {"profile": "none"}
        self._randomized = False
        self._noise: tuple[int, np.random.Generator] | None = None
        self._textures: dict[str, render.RenderTexture2D] = {}  # least recently used first
        self._recoloured: list[PlacedObject] = []

    def _changed(self) -> None:
        self._randomized = True
        self._touch()

    def set_table(self, texture: np.ndarray | None, tint, key: str | None = None) -> None:
        """Swap the workspace's texture (RGBA uint8) and tint: one texture upload, no rebuild; None: as configured.

        The tint is multiplied into the texture's pixels before the upload: SAPIEN's shader takes a
        base-colour texture *instead of* the material's base colour, so a tint set as the base colour
        never showed (collections made before this was fixed record tints their pictures lack). ``key``
        names the texture; an upload is kept per (key, tint) and reused when the two come again.
        """
        if texture is None:
            base_texture, colour = self._table_base
            self.table.set_base_color_texture(base_texture)
            self.table.base_color = colour
        else:
            tint = tuple(round(float(t), 6) for t in tint)
            cached = None if key is None else f"{key}@{tint}"
            uploaded = self._textures.pop(cached, None) if cached is not None else None
            if uploaded is None:
                uploaded = render.RenderTexture2D(_tinted(texture, tint), "R8G8B8A8Unorm")
            if cached is not None:
                self._textures[cached] = uploaded  # re-inserted: the dict's order is least recently used first
                if len(self._textures) > TEXTURE_CACHE:
                    self._textures.pop(next(iter(self._textures)))
            self.table.set_base_color_texture(uploaded)
            self.table.base_color = [1.0, 1.0, 1.0, 1.0]
        self._changed()

    def set_object_colour(self, obj: PlacedObject, rgb) -> None:
        """Recolour ``obj`` (rgb in [0, 1]); None restores its model's colour."""
        if obj.material is None:
            obj.material = obj.entity.find_component_by_type(render.RenderBodyComponent).render_shapes[0].material
        obj.material.base_color = list(obj.model.color) if rgb is None else [*map(float, rgb), 1.0]
        if rgb is not None and obj not in self._recoloured:
            self._recoloured.append(obj)
        self._changed()

    def set_light(self, direction, colour, ambient: float) -> None:
        """Point the directional light along ``direction`` (world, downward) with ``colour``; set the ambient level."""
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        rot, _ = Rotation.align_vectors([d], [[1.0, 0.0, 0.0]])  # a SAPIEN light shines along its +x
        self.light.entity.set_pose(sapien.Pose([0, 0, 0], np.roll(rot.as_quat(), 1)))
        self.light.color = [float(x) for x in colour]
        self.sim.set_ambient_light([float(ambient)] * 3)
        self._changed()

    def set_camera(self, height_offset: float, tilt_deg: float, tilt_axis_deg: float) -> None:
        """Raise the camera by ``height_offset`` m and tilt it ``tilt_deg`` about the horizontal axis at
        ``tilt_axis_deg``; K stays, the recorded world_T_camera and every pixel↔world mapping follow."""
        a = math.radians(tilt_axis_deg)
        tilt = Rotation.from_rotvec(math.radians(tilt_deg) * np.array([math.cos(a), math.sin(a), 0.0]))
        q = tilt * Rotation.from_quat(np.roll(TOP_DOWN, -1))
        self._aim_camera(sapien.Pose([0, 0, self.config.camera_height + float(height_offset)], np.roll(q.as_quat(), 1)))
        self._changed()

    def set_noise(self, sigma: float, seed: int) -> None:
        """Add Gaussian noise of ``sigma`` (of 255, applied in steps of 1/16) to every rgb rendered from now on.

        Each render takes a window at a random offset (drawn from ``seed``) of one fixed bank of
        unit-Gaussian samples: ≈ 0.5 ms at 224² instead of ≈ 2.5 ms for fresh draws.
        """
        self._noise = (int(round(sigma * 16)), np.random.default_rng(seed)) if sigma > 0 else None
        self._changed()

    def noisy(self, rgb: np.ndarray) -> np.ndarray:
        """``rgb`` with this render's pixel noise added (itself when there is none)."""
        if self._noise is None:
            return rgb
        sixteenths, noise_rng = self._noise
        n = rgb.size
        bank = _noise_bank(2 * n)
        start = int(noise_rng.integers(len(bank) - n))
        unit16 = bank[start:start + n].reshape(rgb.shape).astype(np.int32)
        return np.clip(rgb + ((unit16 * sixteenths + 128) >> 8), 0, 255).astype(np.uint8)

    def reset(self) -> None:
        """Back to the configured table, light, camera and colours (nothing is touched if nothing was changed)."""
        if not self._randomized:
            return
        self.set_table(None, None)
        for obj in self._recoloured:
            self.set_object_colour(obj, None)
        self._recoloured.clear()
        ambient, pose, colour = self._light_base
        self.light.entity.set_pose(pose)
        self.light.color = colour
        self.sim.set_ambient_light(ambient)
        self._aim_camera(sapien.Pose([0, 0, self.config.camera_height], TOP_DOWN))
        self._noise = None
        self.randomization = {"profile": "none"}
        self._randomized = False
        self._touch()
