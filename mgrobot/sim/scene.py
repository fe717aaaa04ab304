"""The SAPIEN grasp scene: a 40 cm workspace, one top-down RGB camera, a fixed light (docs/DESIGN.md §5).

:class:`GraspScene` composes the simulator: its physics scene, the table, the camera and the
objects; how it looks is its :class:`~mgrobot.sim.appearance.Appearance`, the camera's geometry
is :mod:`mgrobot.sim.camera` over :meth:`GraspScene.camera_record`, objects are built by
:mod:`mgrobot.sim.bodies` and laid on the table by :mod:`mgrobot.sim.layouts`. Everything that
moves the world goes through :meth:`GraspScene.step` or :meth:`GraspScene.touch`, so
:meth:`GraspScene.observe` can reuse the last render while nothing has moved: the "after" image
of one trial is the "before" image of the next, and a trial usually costs one render.

Frames: world z up, table top at z = 0, workspace centred on the origin. The image has u → world
+x and v → world −y (:mod:`mgrobot.sim.camera`).
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import sapien
import sapien.physx as physx
import sapien.render as render

from mgdata.errors import DataError
from mgdata.episode.records import Camera, SceneObject

from mgrobot.sim.appearance import LIGHTS, Appearance, table_material, workspace_texture
from mgrobot.sim.bodies import PlacedObject, rigid_body
from mgrobot.sim.camera import TOP_DOWN
from mgrobot.sim.config import PhysicsConfig, SceneConfig
from mgrobot.sim.objects import ObjectModel

__all__ = ["BODY_CACHE", "GraspScene", "Observation", "PhysicsConfig", "PlacedObject", "SceneConfig", "SimStats"]

TABLE_HALF = 0.6  # the table is larger than the view so nothing is ever seen falling off an edge
BODY_CACHE = 256  # object bodies a scene keeps built for reuse (≈ 3 ms each to rebuild; a few MB for 256)


@dataclass
class SimStats:
    """Running totals, so a collector can report where its time goes."""

    steps: int = 0
    renders: int = 0
    step_s: float = 0.0
    render_s: float = 0.0
    drops: int = 0  # random-orientation drops of layouts.place_object (rest "random")
    rest_fallbacks: int = 0  # drops that did not come to rest in the workspace and were re-placed broadest side down


@dataclass
class Observation:
    """One render: colour, per-pixel entity id (``per_scene_id``), depth along the optical axis (m)."""

    rgb: np.ndarray
    seg: np.ndarray
    depth: np.ndarray
    object_ids: tuple[int, ...] = ()

    def mask(self, obj: "PlacedObject | None" = None) -> np.ndarray:
        """Pixels of ``obj``, or of any placed object when ``obj`` is None."""
        if obj is None:
            return np.isin(self.seg, self.object_ids)
        return self.seg == obj.seg_id


class GraspScene:
    """The simulated workspace (not thread-safe).

    SAPIEN's physics defaults are process-global; each scene sets them before it builds and pins
    its own values on every body it adds, so several scenes can live in one process.
    """

    def __init__(self, config: SceneConfig = SceneConfig()):
        self.config = config
        if config.lighting_id not in LIGHTS:
            raise DataError(f"lighting_id {config.lighting_id!r}: choose one of {', '.join(LIGHTS)}")
        half_view = config.camera_height * math.tan(math.radians(config.fovy_deg) / 2)
        if half_view < config.workspace / 2:
            raise DataError(f"camera sees {2 * half_view:.3f} m, less than the {config.workspace} m workspace; "
                            "raise fovy_deg or camera_height")
        ph = config.physics
        scene_cfg = physx.PhysxSceneConfig()
        scene_cfg.enable_tgs, scene_cfg.enable_pcm = ph.tgs, ph.pcm
        physx.set_scene_config(scene_cfg)
        body_cfg = physx.PhysxBodyConfig()
        body_cfg.solver_position_iterations = ph.position_iterations
        body_cfg.solver_velocity_iterations = ph.velocity_iterations
        physx.set_body_config(body_cfg)
        shape_cfg = physx.PhysxShapeConfig()
        shape_cfg.contact_offset, shape_cfg.rest_offset = ph.contact_offset, ph.rest_offset
        physx.set_shape_config(shape_cfg)
        render.set_camera_shader_dir(config.shader)

        tex = workspace_texture(config.texture_id)  # validates the id before anything is built
        self.objects: list[PlacedObject] = []
        self._cache: OrderedDict[str, PlacedObject] = OrderedDict()  # least recently added first
        self._version = 0
        self._observed: tuple[int, Observation] | None = None
        self.stats = SimStats()
        self.sim = sapien.Scene()
        self.sim.set_timestep(ph.timestep)
        self.object_material = physx.PhysxMaterial(ph.object_friction, ph.object_friction, 0.0)
        self.finger_material = physx.PhysxMaterial(ph.finger_friction, ph.finger_friction, 0.0)
        workspace = table_material(tex)
        self._build_table(workspace)
        self.appearance = Appearance(self.sim, config, workspace, self._aim_camera, self.touch)
        self._build_camera()

    def _build_table(self, workspace: render.RenderMaterial):
        """A static box larger than the view, and the workspace square on it in ``workspace``'s material."""
        c = self.config
        mat = physx.PhysxMaterial(c.physics.table_friction, c.physics.table_friction, 0.0)
        b = self.sim.create_actor_builder()
        b.add_box_collision(sapien.Pose([0, 0, -0.025]), [TABLE_HALF, TABLE_HALF, 0.025], material=mat)
        b.add_box_visual(sapien.Pose([0, 0, -0.026]), [TABLE_HALF, TABLE_HALF, 0.025],
                         render.RenderMaterial(base_color=[0.16, 0.16, 0.18, 1.0]))
        self.table = b.build_static("table")
        h = c.workspace / 2
        quad = render.RenderShapeTriangleMesh(
            np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32),
            np.array([[0, 1, 2], [0, 2, 3]], np.uint32), np.tile(np.float32([0, 0, 1]), (4, 1)),
            np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32), workspace)
        comp = render.RenderBodyComponent()
        comp.attach(quad)
        self.table.add_component(comp)

    def _build_camera(self):
        c = self.config
        self.camera = self.sim.add_camera("top", c.image_size, c.image_size, math.radians(c.fovy_deg), 0.05, 2.0)
        self.camera.entity.set_pose(sapien.Pose([0, 0, c.camera_height], TOP_DOWN))
        self.sim.update_render()
        K = np.array(self.camera.get_intrinsic_matrix(), np.float64)
        K[0, 2] -= 0.5  # SAPIEN counts pixel corners; integer pixel indices should be pixel centres
        K[1, 2] -= 0.5
        self.K = K
        self._read_extrinsics()

    def _aim_camera(self, pose: sapien.Pose) -> None:
        """Put the camera at ``pose`` (the appearance's jitter); K stays, world_T_camera follows."""
        self.camera.entity.set_pose(pose)
        self._read_extrinsics()

    def _read_extrinsics(self):
        extr = np.eye(4)
        extr[:3] = self.camera.get_extrinsic_matrix()
        self.world_T_camera = np.linalg.inv(extr)

    def camera_record(self) -> Camera:
        """The camera as an episode records it and a policy sees it (:mod:`mgrobot.sim.camera` maps its pixels)."""
        return Camera(self.K.copy(), self.world_T_camera.copy(), self.config.image_size, self.config.image_size)

    # ------------------------------------------------------------------ objects

    def add_object(self, model: ObjectModel) -> PlacedObject:
        """Put ``model`` into the scene, parked out of view until placed; bodies are built once per model and
        the :data:`BODY_CACHE` most recently added are kept (a generated set has thousands of models)."""
        obj = self._cache.get(model.id)
        if obj is None or obj.model is not model:
            obj = self._cache[model.id] = rigid_body(model, self.object_material, self.config.physics)
            stale = [k for k, o in self._cache.items() if o not in self.objects and o is not obj]
            for key in stale[:max(0, len(self._cache) - BODY_CACHE)]:
                del self._cache[key]
        self._cache.move_to_end(model.id)
        if obj not in self.objects:
            self.sim.add_entity(obj.entity)
            obj.seg_id = obj.entity.per_scene_id
            self.objects.append(obj)
            self._park(obj)
        return obj

    def in_play(self) -> list[PlacedObject]:
        """The objects on the table; parked ones (kinematic, out of view) are out of play."""
        return [o for o in self.objects if not o.body.kinematic]

    def records(self, first: PlacedObject | None = None) -> list[SceneObject]:
        """Records of the objects in play, ``first`` (the one a grasp aims at, whose pose the
        trajectory tracks) listed first."""
        return [o.record() for o in sorted(self.in_play(), key=lambda o: o is not first)]

    def remove_object(self, obj: PlacedObject):
        self.sim.remove_entity(obj.entity)
        self.objects.remove(obj)
        self.touch()

    def set_object(self, model: ObjectModel) -> PlacedObject:
        """Make ``model`` the only object in the scene (cheap: re-adds a cached body)."""
        for other in list(self.objects):
            if other.model is not model:
                self.remove_object(other)
        return self.add_object(model)

    def _park(self, obj: PlacedObject):
        k = self.objects.index(obj)
        obj.entity.set_pose(sapien.Pose([2.0 + 0.5 * k, 2.0, 0.5]))
        obj.body.set_linear_velocity([0, 0, 0])
        obj.body.set_angular_velocity([0, 0, 0])
        obj.body.kinematic = True
        self.touch()

    def settle(self, max_s: float | None = None, hold: int = 1) -> int:
        """Step until every placed object has been at rest for ``hold`` steps in a row (or ``max_s``
        passes); returns the steps taken, all of ``max_s`` when something may still move."""
        max_steps = int((self.config.settle_max_s if max_s is None else max_s) / self.config.physics.timestep)
        v = self.config.settle_speed
        still = 0
        for k in range(1, max_steps + 1):
            self.step()
            at_rest = k >= 4 and all(o.body.kinematic or (np.linalg.norm(o.body.linear_velocity) < v
                                                          and np.linalg.norm(o.body.angular_velocity) * 0.05 < v)
                                     for o in self.objects)
            still = still + 1 if at_rest else 0
            if still >= hold:
                return k
        return max_steps

    # ------------------------------------------------------------------ time and images

    def step(self, n: int = 1):
        t = time.perf_counter()
        for _ in range(n):
            self.sim.step()
        self.stats.step_s += time.perf_counter() - t
        self.stats.steps += n
        self._version += 1

    def touch(self):
        """Mark the world as changed (a teleport) so the next observation renders afresh."""
        self._version += 1

    def observe(self) -> Observation:
        """The current view; re-renders only if something moved since the last one."""
        if self._observed is not None and self._observed[0] == self._version:
            return self._observed[1]
        t = time.perf_counter()
        self.sim.update_render()
        self.camera.take_picture()
        rgb = (np.clip(self.camera.get_picture("Color")[..., :3], 0, 1) * 255 + 0.5).astype(np.uint8)
        rgb = self.appearance.noisy(rgb)
        if self.config.shader == "minimal":
            ps = self.camera.get_picture("PositionSegmentation")
            depth = (-ps[..., 2]).astype(np.float32) / 1000.0
            seg = ps[..., 3].astype(np.int32)
        else:
            depth = (-self.camera.get_picture("Position")[..., 2]).astype(np.float32)
            seg = self.camera.get_picture("Segmentation")[..., 1].astype(np.int32)
        obs = Observation(rgb, seg, depth, tuple(o.seg_id for o in self.objects))
        self._observed = (self._version, obs)
        self.stats.render_s += time.perf_counter() - t
        self.stats.renders += 1
        return obs

    def render(self, obj: PlacedObject | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb uint8 H×W×3, mask bool H×W of ``obj`` — or of all objects —, depth float32 m)."""
        obs = self.observe()
        return obs.rgb, obs.mask(obj), obs.depth
