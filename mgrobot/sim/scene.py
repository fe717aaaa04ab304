"""The SAPIEN grasp scene: a 40 cm workspace, one top-down RGB camera, a fixed light (docs/DESIGN.md §5).

:class:`GraspScene` owns the simulator. Everything that moves the world goes through
:meth:`GraspScene.step` or :meth:`GraspScene.touch`, so :meth:`GraspScene.observe` can reuse the
last render while nothing has moved: the "after" image of one trial is the "before" image of the
next, and a trial usually costs one render.

Frames: world z up, table top at z = 0, workspace centred on the origin. The image has u → world
+x and v → world −y. ``world_T_camera`` is camera→world in the OpenCV convention (x right, y down,
z forward) and ``K`` puts integer pixel indices at pixel centres.
"""

from __future__ import annotations

import functools
import math
import time
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import sapien
import sapien.physx as physx
import sapien.render as render
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from mgdata.errors import DataError
from mgdata.records import Camera, SceneObject

from mgrobot.sim.constants import RESTS, TEXTURES
from mgrobot.sim.objects import ObjectModel

TABLE_HALF = 0.6  # the table is larger than the view so nothing is ever seen falling off an edge
BODY_CACHE = 256  # object bodies a scene keeps built for reuse (≈ 3 ms each to rebuild; a few MB for 256)
TEXTURE_CACHE = 512  # uploaded table textures a scene keeps (64 kB each at 128²)
_Q_TOP_DOWN = [0.5, -0.5, 0.5, 0.5]  # (w, x, y, z): a SAPIEN camera looking straight down, image-up = world +y


@dataclass(frozen=True)
class PhysicsConfig:
    """PhysX settings measured to hold grasps (docs/DESIGN.md §5); 12/1 iterations is the fast profile."""

    timestep: float = 1 / 240
    position_iterations: int = 20
    velocity_iterations: int = 2
    contact_offset: float = 0.005
    rest_offset: float = 0.0
    finger_friction: float = 1.0
    object_friction: float = 0.6
    table_friction: float = 0.5
    tgs: bool = True
    pcm: bool = True


@dataclass(frozen=True)
class SceneConfig:
    image_size: int = 224
    workspace: float = 0.4
    camera_height: float = 0.75
    fovy_deg: float = 32.0  # 0.4 m fills ≈ 208 of 224 px at 0.75 m
    texture_id: str = "grey"
    lighting_id: str = "default"
    shader: str = "minimal"  # Color + PositionSegmentation in one picture (≈ half the cost of "default")
    place_margin: float = 0.02  # keep placed objects this far inside the workspace edge
    settle_max_s: float = 1.0
    settle_speed: float = 0.01  # m/s and rad/s·(0.05 m) below which an object counts as at rest
    rest: str = "broadest"  # place_object: "broadest" side down, or "random" (dropped from any 3-D orientation)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)


@dataclass
class SimStats:
    """Running totals, so a collector can report where its time goes."""

    steps: int = 0
    renders: int = 0
    step_s: float = 0.0
    render_s: float = 0.0
    drops: int = 0  # random-orientation drops of place_object (rest "random")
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


class PlacedObject:
    """An object model living in the scene as a dynamic rigid body."""

    def __init__(self, model: ObjectModel, entity: sapien.Entity, body: physx.PhysxRigidDynamicComponent):
        self.model, self.entity, self.body = model, entity, body
        self.seg_id = -1  # the entity's per_scene_id, which SAPIEN reassigns on every add
        self.material: render.RenderMaterial | None = None  # its render material, recoloured by randomization

    @property
    def pose7(self) -> np.ndarray:
        p = self.entity.pose
        return np.concatenate([p.p, p.q]).astype(np.float64)

    def record(self) -> SceneObject:
        return SceneObject(self.model.id, self.model.set, self.model.mesh_hash, self.model.scale, self.pose7,
                           source=self.model.source)

    def __repr__(self) -> str:
        return f"PlacedObject({self.model.id!r}, pose={np.round(self.pose7, 3).tolist()})"


def _texture(texture_id: str, size: int = 256) -> np.ndarray | None:
    """Procedural workspace textures (RGBA uint8), seeded: 'grey' is the paper's plain workspace."""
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


LIGHTS = {"default": ([0.45, 0.45, 0.45], [0.3, 0.2, -1.0], [0.75, 0.75, 0.75]),
          "dim": ([0.25, 0.25, 0.25], [-0.4, 0.3, -1.0], [0.5, 0.5, 0.5])}


def _tinted(texture: np.ndarray, tint) -> np.ndarray:
    """An RGBA uint8 texture with its colour channels multiplied by ``tint`` (RGB in [0, 1])."""
    out = texture.copy()
    out[..., :3] = np.clip(texture[..., :3] * np.asarray(tint, np.float32)[:3] + 0.5, 0, 255)
    return out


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

        tex = _texture(config.texture_id)  # validates the id before anything is built
        self.sim = sapien.Scene()
        self.sim.set_timestep(ph.timestep)
        self.object_material = physx.PhysxMaterial(ph.object_friction, ph.object_friction, 0.0)
        self.finger_material = physx.PhysxMaterial(ph.finger_friction, ph.finger_friction, 0.0)
        self._build_table(tex)
        self._build_light()
        self._build_camera()
        self.randomization: dict = {"profile": "none"}  # what mgrobot.sim.randomize last applied
        self._randomized = False
        self._noise: tuple[float, np.random.Generator] | None = None
        self._textures: dict[str, render.RenderTexture2D] = {}
        self.objects: list[PlacedObject] = []
        self._cache: OrderedDict[str, PlacedObject] = OrderedDict()  # least recently added first
        self._version = 0
        self._observed: tuple[int, Observation] | None = None
        self.stats = SimStats()

    # ------------------------------------------------------------------ building

    def _build_table(self, tex: np.ndarray | None):
        c = self.config
        mat = physx.PhysxMaterial(c.physics.table_friction, c.physics.table_friction, 0.0)
        b = self.sim.create_actor_builder()
        b.add_box_collision(sapien.Pose([0, 0, -0.025]), [TABLE_HALF, TABLE_HALF, 0.025], material=mat)
        b.add_box_visual(sapien.Pose([0, 0, -0.026]), [TABLE_HALF, TABLE_HALF, 0.025],
                         render.RenderMaterial(base_color=[0.16, 0.16, 0.18, 1.0]))
        self.table = b.build_static("table")
        colour = [0.5, 0.5, 0.5, 1.0] if tex is None else [1.0, 1.0, 1.0, 1.0]
        material = render.RenderMaterial(base_color=colour, roughness=0.9)
        base_texture = None
        if tex is not None:
            base_texture = render.RenderTexture2D(tex, "R8G8B8A8Unorm")
            material.set_base_color_texture(base_texture)
        self._table_material, self._table_base = material, (base_texture, colour)
        h = c.workspace / 2
        quad = render.RenderShapeTriangleMesh(
            np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32),
            np.array([[0, 1, 2], [0, 2, 3]], np.uint32), np.tile(np.float32([0, 0, 1]), (4, 1)),
            np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32), material)
        comp = render.RenderBodyComponent()
        comp.attach(quad)
        self.table.add_component(comp)

    def _build_light(self):
        ambient, direction, colour = LIGHTS[self.config.lighting_id]
        self.sim.set_ambient_light(ambient)
        self._light = self.sim.add_directional_light(direction, colour, shadow=False)
        self._light_base = (ambient, self._light.entity_pose, list(colour))

    def _build_camera(self):
        c = self.config
        self.camera = self.sim.add_camera("top", c.image_size, c.image_size, math.radians(c.fovy_deg), 0.05, 2.0)
        # a SAPIEN camera looks along its +x with +z up; this turns it to look down with image-up = world +y
        self.camera.entity.set_pose(sapien.Pose([0, 0, c.camera_height], _Q_TOP_DOWN))
        self.sim.update_render()
        K = np.array(self.camera.get_intrinsic_matrix(), np.float64)
        K[0, 2] -= 0.5  # SAPIEN counts pixel corners; integer pixel indices should be pixel centres
        K[1, 2] -= 0.5
        self.K = K
        self._K_inv = np.linalg.inv(K)
        self._read_extrinsics(c.camera_height)

    def _read_extrinsics(self, height: float):
        extr = np.eye(4)
        extr[:3] = self.camera.get_extrinsic_matrix()
        self.world_T_camera = np.linalg.inv(extr)
        self._camera_height = height
        self._ray_z = None  # per-pixel world-z of the unit-depth ray; None: exactly top-down

    # ------------------------------------------------------------------ randomization (mgrobot.sim.randomize)

    def set_table(self, texture: np.ndarray | None, tint, key: str | None = None) -> None:
        """Swap the workspace's texture (RGBA uint8) and tint: one texture upload, no rebuild; None: as configured.

        The tint is multiplied into the texture's pixels before the upload: SAPIEN's shader takes a
        base-colour texture *instead of* the material's base colour, so a tint set as the base colour
        never showed (collections made before this was fixed record tints their pictures lack). ``key``
        names the texture; an upload is kept per (key, tint) and reused when the two come again.
        """
        if texture is None:
            base_texture, colour = self._table_base
            self._table_material.set_base_color_texture(base_texture)
            self._table_material.base_color = colour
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
            self._table_material.set_base_color_texture(uploaded)
            self._table_material.base_color = [1.0, 1.0, 1.0, 1.0]
        self._randomized = True
        self.touch()

    def set_object_colour(self, obj: PlacedObject, rgb) -> None:
        """Recolour ``obj`` (rgb in [0, 1]); None restores its model's colour."""
        if obj.material is None:
            obj.material = obj.entity.find_component_by_type(render.RenderBodyComponent).render_shapes[0].material
        obj.material.base_color = list(obj.model.color) if rgb is None else [*map(float, rgb), 1.0]
        self._randomized = True
        self.touch()

    def set_light(self, direction, colour, ambient: float) -> None:
        """Point the directional light along ``direction`` (world, downward) with ``colour``; set the ambient level."""
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        rot, _ = Rotation.align_vectors([d], [[1.0, 0.0, 0.0]])  # a SAPIEN light shines along its +x
        self._light.entity.set_pose(sapien.Pose([0, 0, 0], np.roll(rot.as_quat(), 1)))
        self._light.color = [float(x) for x in colour]
        self.sim.set_ambient_light([float(ambient)] * 3)
        self._randomized = True
        self.touch()

    def set_camera(self, height_offset: float, tilt_deg: float, tilt_axis_deg: float) -> None:
        """Raise the camera by ``height_offset`` m and tilt it ``tilt_deg`` about the horizontal axis at
        ``tilt_axis_deg``; K stays, world_T_camera and every pixel↔world mapping follow."""
        height = self.config.camera_height + float(height_offset)
        a = math.radians(tilt_axis_deg)
        tilt = Rotation.from_rotvec(math.radians(tilt_deg) * np.array([math.cos(a), math.sin(a), 0.0]))
        q = tilt * Rotation.from_quat(np.roll(_Q_TOP_DOWN, -1))
        self.camera.entity.set_pose(sapien.Pose([0, 0, height], np.roll(q.as_quat(), 1)))
        self._read_extrinsics(height)
        if tilt_deg:
            a, b, c = self.world_T_camera[2, :3] @ self._K_inv  # a ray's world z is linear in (u, v)
            n = self.config.image_size
            self._ray_z = a * np.arange(n)[None, :] + b * np.arange(n)[:, None] + c
        self._randomized = True
        self.touch()

    def set_noise(self, sigma: float, seed: int) -> None:
        """Add Gaussian noise of ``sigma`` (of 255, applied in steps of 1/16) to every rgb rendered from now on.

        Each render takes a window at a random offset (drawn from ``seed``) of one fixed bank of
        unit-Gaussian samples: ≈ 0.5 ms at 224² instead of ≈ 2.5 ms for fresh draws.
        """
        self._noise = (int(round(sigma * 16)), np.random.default_rng(seed)) if sigma > 0 else None
        self._randomized = True
        self.touch()

    def reset_randomization(self) -> None:
        """Back to the configured table, light, camera and colours (nothing is touched if nothing was changed)."""
        if not self._randomized:
            return
        self.set_table(None, None)
        for obj in self._cache.values():
            if obj.material is not None:
                self.set_object_colour(obj, None)
        ambient, pose, colour = self._light_base
        self._light.entity.set_pose(pose)
        self._light.color = colour
        self.sim.set_ambient_light(ambient)
        self.camera.entity.set_pose(sapien.Pose([0, 0, self.config.camera_height], _Q_TOP_DOWN))
        self._read_extrinsics(self.config.camera_height)
        self._noise = None
        self.randomization = {"profile": "none"}
        self._randomized = False
        self.touch()

    # ------------------------------------------------------------------ objects

    def _build_object(self, model: ObjectModel) -> PlacedObject:
        entity = sapien.Entity()
        entity.name = model.id
        body = physx.PhysxRigidDynamicComponent()
        volume = sum(_hull_volume(p) for p in model.parts)
        ph = self.config.physics
        for part in model.parts:
            shape = physx.PhysxCollisionShapeConvexMesh(part, [1.0, 1.0, 1.0], self.object_material)
            shape.set_density(model.mass / volume)
            shape.set_contact_offset(ph.contact_offset)
            shape.set_rest_offset(ph.rest_offset)
            body.attach(shape)
        # SAPIEN's body/shape configs are process-global: pin this scene's values on the body itself
        body.set_solver_position_iterations(ph.position_iterations)
        body.set_solver_velocity_iterations(ph.velocity_iterations)
        if len(body.collision_shapes) != len(model.parts):
            lost = len(model.parts) - len(body.collision_shapes)
            raise DataError(f"{model.id}: {lost} collision part(s) failed to cook")
        entity.add_component(body)
        entity.add_component(_render_body(model))
        return PlacedObject(model, entity, body)

    def add_object(self, model: ObjectModel) -> PlacedObject:
        """Put ``model`` into the scene, parked out of view until placed; bodies are built once per model and
        the :data:`BODY_CACHE` most recently added are kept (a generated set has thousands of models)."""
        obj = self._cache.get(model.id)
        if obj is None or obj.model is not model:
            obj = self._cache[model.id] = self._build_object(model)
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

    def place_object(self, obj: PlacedObject, rng: np.random.Generator, xy: tuple[float, float] | None = None,
                     yaw: float | None = None, settle: bool = True, quat=None, drop_s: float = 0.75,
                     drop_damping: tuple[float, float] = (2.0, 20.0)) -> PlacedObject:
        """Put ``obj`` on the table at a random (or given) xy inside the workspace.

        Rest "broadest", or a given ``yaw`` or ``quat`` (w, x, y, z): broadest side down (``quat``,
        default the model's ``rest_quat``) turned by a random (or given) yaw, 1 mm above the table.
        Rest "random" (the paper's "placed in a random pose"): dropped from a uniformly random 3-D
        orientation, lowest point 5 mm up, and left to settle for at most ``drop_s`` under extra
        ``drop_damping`` (linear, angular, 1/s: PhysX has no rolling resistance, and without it a ball
        or a cylinder on its side rocks or rolls for seconds); an object still moving then, or not
        wholly inside the workspace, is re-placed broadest side down and counted in
        ``stats.rest_fallbacks``. Without ``settle`` the caller settles, undamped and unchecked.
        """
        if self.config.rest not in RESTS:
            raise DataError(f"rest {self.config.rest!r}: choose one of {', '.join(RESTS)}")
        model = obj.model
        drop = self.config.rest == "random" and yaw is None and quat is None
        if drop:
            q = rng.normal(size=4)  # normalised: uniform on SO(3)
            rot = Rotation.from_quat(np.roll(q / np.linalg.norm(q), -1))
            lift = 0.005
        else:
            if yaw is None:
                yaw = float(rng.uniform(-math.pi, math.pi))
            rest = model.rest_quat if quat is None else quat
            rot = Rotation.from_euler("z", yaw) * Rotation.from_quat(np.roll(rest, -1))
            lift = 0.001
        pts = rot.apply(model.vertices)
        lo, hi = pts.min(0), pts.max(0)
        centre = (lo + hi) / 2
        given_xy = xy
        if xy is None:
            room = self.config.workspace / 2 - self.config.place_margin - (hi - lo)[:2] / 2
            room = np.maximum(room, 0.0)
            xy = rng.uniform(-room, room)
        pos = np.array([xy[0] - centre[0], xy[1] - centre[1], lift - lo[2]])
        obj.body.kinematic = False
        obj.entity.set_pose(sapien.Pose(pos, np.roll(rot.as_quat(), 1)))
        obj.body.set_linear_velocity([0, 0, 0])
        obj.body.set_angular_velocity([0, 0, 0])
        self.touch()
        if not settle:
            return obj
        if not drop:
            self.settle()
            return obj
        self.stats.drops += 1
        damping = obj.body.linear_damping, obj.body.angular_damping
        obj.body.set_linear_damping(drop_damping[0])
        obj.body.set_angular_damping(drop_damping[1])
        # 8 still steps in a row: a body tipping over an edge passes the speed test for a step or two
        rested = self.settle(drop_s, hold=8) < int(drop_s / self.config.physics.timestep)
        obj.body.set_linear_damping(damping[0])
        obj.body.set_angular_damping(damping[1])
        if rested:
            p = obj.entity.pose
            world = Rotation.from_quat(np.roll(p.q, -1)).apply(model.vertices) + p.p
            if np.abs(world[:, :2]).max() <= self.config.workspace / 2 and world[:, 2].min() > -0.01:
                return obj
        self.stats.rest_fallbacks += 1
        return self.place_object(obj, rng, xy=given_xy, quat=model.rest_quat)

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

    def on_table(self, obj: PlacedObject) -> bool:
        """The object's centre is over the workspace and not fallen."""
        x, y, z = obj.pose7[:3]
        h = self.config.workspace / 2
        return abs(x) < h and abs(y) < h and z > -0.01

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
        if self._noise is not None:
            rgb = self._add_noise(rgb)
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

    def _add_noise(self, rgb: np.ndarray) -> np.ndarray:
        sixteenths, noise_rng = self._noise
        n = rgb.size
        bank = _noise_bank(2 * n)
        start = int(noise_rng.integers(len(bank) - n))
        unit16 = bank[start:start + n].reshape(rgb.shape).astype(np.int32)
        return np.clip(rgb + ((unit16 * sixteenths + 128) >> 8), 0, 255).astype(np.uint8)

    def render(self, obj: PlacedObject | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb uint8 H×W×3, mask bool H×W of ``obj`` — or of all objects —, depth float32 m)."""
        obs = self.observe()
        return obs.rgb, obs.mask(obj), obs.depth

    # ------------------------------------------------------------------ geometry

    def camera_record(self) -> Camera:
        return Camera(self.K.copy(), self.world_T_camera.copy(), self.config.image_size, self.config.image_size)

    def pixel_to_world(self, u: float, v: float, depth: float | None = None) -> np.ndarray:
        """World point seen at pixel (u, v): at ``depth`` (m along the optical axis) or on the table plane."""
        ray_cam = self._K_inv @ np.array([u, v, 1.0])
        R, t = self.world_T_camera[:3, :3], self.world_T_camera[:3, 3]
        ray = R @ ray_cam
        if depth is None:
            depth = -t[2] / ray[2]  # ray_cam has z = 1, so the scale is the optical-axis depth
        return t + ray * float(depth)

    def world_to_pixel(self, point) -> tuple[float, float]:
        cam = np.linalg.inv(self.world_T_camera) @ np.append(np.asarray(point, float), 1.0)
        uvw = self.K @ cam[:3]
        return float(uvw[0] / uvw[2]), float(uvw[1] / uvw[2])

    @property
    def metres_per_pixel(self) -> float:
        """Size of one pixel on the table plane."""
        return self._camera_height / self.K[0, 0]

    def height_map(self, depth: np.ndarray) -> np.ndarray:
        """Height above the table (m) of what each pixel sees (exact for a top-down or tilted camera)."""
        if self._ray_z is None:
            return (self._camera_height - depth).astype(np.float32)
        return (self.world_T_camera[2, 3] + depth * self._ray_z).astype(np.float32)


@functools.lru_cache(maxsize=4)
def _noise_bank(n: int) -> np.ndarray:
    """``n`` samples of 16·N(0, 1) as int8, the same in every process (GraspScene.set_noise)."""
    bank = np.random.default_rng(0).standard_normal(n, dtype=np.float32) * 16
    return np.clip(np.rint(bank), -127, 127).astype(np.int8)


def _hull_volume(points: np.ndarray) -> float:
    return float(ConvexHull(points).volume)


def _render_body(model: ObjectModel) -> render.RenderBodyComponent:
    """Render mesh: flat-shaded (faces unshared) for procedural solids, smooth for scans."""
    v, f = model.vertices, model.faces.astype(np.uint32)
    tri = v[f]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    if model.smooth:
        vn = np.zeros_like(v)
        np.add.at(vn, f.reshape(-1), np.repeat(normals, 3, axis=0))
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        verts, faces, vnormals = v, f, vn
    else:
        verts = tri.reshape(-1, 3)
        faces = np.arange(len(verts), dtype=np.uint32).reshape(-1, 3)
        vnormals = np.repeat(normals, 3, axis=0)
    material = render.RenderMaterial(base_color=list(model.color), roughness=0.6, specular=0.3)
    shape = render.RenderShapeTriangleMesh(verts.astype(np.float32), faces, vnormals.astype(np.float32),
                                           np.zeros((len(verts), 2), np.float32), material)
    comp = render.RenderBodyComponent()
    comp.attach(shape)
    return comp
