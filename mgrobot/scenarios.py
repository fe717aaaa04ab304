"""Evaluation scenarios (paper §IV and VGN's protocol): scenes, attempts and when a round ends.

- ``singular``: each object alone, ``grasps`` attempts on it. A success re-places it at a random
  pose; a failure leaves it where it is (as in the paper), except that it is re-placed after
  ``replace_after_failures`` failures in a row (a deterministic policy would otherwise repeat one
  failure forever) or when it has left the workspace.
- ``isolated``: ``isolated_objects`` objects placed apart at once; a success removes the lifted
  object; the round ends when the workspace is empty or after ``isolated_failures`` failures.
- ``clutter``: ``clutter_objects`` objects dropped one after another (random 3-D orientation)
  into a box that is then taken away, leaving a pile; a success removes the object that was
  lifted (the gripper reports which one rose); the round ends when the workspace is empty or
  after ``clutter_failures`` failures in a row. Objects that fall out of the workspace are
  removed and count as not decluttered.
- ``texture``: ``singular`` once per workspace texture of ``textures`` (none seen in training,
  which is all on the plain grey workspace).

Sets smaller than a round's object count are drawn with repeats; a repeated model gets the
instance id ``<id>#2`` in the scene, and its attempts count under the model's id. Every attempt
yields an :class:`Attempt` record and, when asked for, an :class:`mgdata.records.Episode`
(collector "eval") for MCAP logging. Seeds derive from (seed, set, object or round) — not from
the policy or the texture — so every policy and texture meets the same first scene of each
object and round.

SAPIEN (and the mesh loader) are imported where a scene is built or a set is loaded, so the CLI
can define ``metagrasp evaluate`` from this module's names without starting the simulator.
"""

from __future__ import annotations

import dataclasses
import math
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from typing import TYPE_CHECKING

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from mgdata.errors import DataError
from mgdata.records import Episode, Grasp

from .policies import GraspPlan, Policy, PolicyObservation

if TYPE_CHECKING:
    from .gripper import GraspOutcome
    from .objects import ObjectModel
    from .scene import GraspScene

SCENARIOS = ("singular", "isolated", "clutter", "texture")
UNSEEN_TEXTURES = ("checker", "wood", "cloth")
PROFILES = ("default", "fast")
MIN_VISIBLE = 20  # pixels; fewer means the object fell out of view
_PILE_BOX_HALF = 0.11  # m: clutter objects are dropped into a 22 cm box, taken away before the first grasp
_APART_GAP = 0.03  # m kept free between isolated objects (room for a finger), relaxed if they do not fit


@dataclass(frozen=True)
class ScenarioConfig:
    grasps: int = 20
    replace_after_failures: int = 3
    rounds: int = 10
    isolated_objects: int = 6
    isolated_failures: int = 6
    clutter_objects: int = 10
    clutter_failures: int = 2
    textures: tuple[str, ...] = UNSEEN_TEXTURES
    image_size: int = 224
    profile: str = "default"
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "textures", tuple(self.textures))
        for name in ("grasps", "replace_after_failures", "rounds", "isolated_objects", "isolated_failures",
                     "clutter_objects", "clutter_failures"):
            if getattr(self, name) < 1:
                raise DataError(f"{name}: must be ≥ 1, got {getattr(self, name)}")
        if self.image_size < 32:
            raise DataError(f"image_size: must be ≥ 32, got {self.image_size}")
        if self.profile not in PROFILES:
            raise DataError(f"profile: {self.profile!r} is not one of {', '.join(PROFILES)}")
        if self.seed < 0:
            raise DataError(f"seed: must be ≥ 0, got {self.seed}")
        from .scene import TEXTURES

        bad = [t for t in self.textures if t not in TEXTURES]
        if bad or not self.textures:
            raise DataError(f"textures: {bad or 'none'} not among {', '.join(TEXTURES)}")


@dataclass
class Attempt:
    """One grasp attempt. ``object_id`` (a model id): the object alone in the scene, else the one
    lifted, else the one under (or nearest to) the grasp pixel; ``lifted`` is the instance id.
    ``round``: the object's index (singular, texture) or the round's."""

    policy: str
    scenario: str
    set: str
    object_id: str
    success: bool
    reason: str
    u: int
    v: int
    angle: float
    angle_index: int
    score: float
    texture: str
    round: int
    lifted: str | None
    width: float
    plan_s: float
    grasp_s: float
    extras: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class Round:
    """A multi-object round: how many objects were in play at the start and how many a grasp removed."""

    texture: str
    index: int
    placed: int
    removed: int
    lost: int  # fell out of the workspace
    attempts: int
    ended: str  # empty | failures | no_plan | attempt_cap

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def counted_failures(outcomes: list[bool], consecutive: bool) -> int:
    """Failures that count against a round's budget: all of them (isolated), or only those since
    the last success (clutter, VGN's "two failures in a row")."""
    if not consecutive:
        return outcomes.count(False)
    run = 0
    for ok in outcomes:
        run = 0 if ok else run + 1
    return run


def resolve_objects(spec: str) -> tuple[str, list[ObjectModel]]:
    """(set name, models) for an embedded set name or a folder of meshes (unreadable files skipped)."""
    from .objects import SET_NAMES, load_mesh_folder, object_set

    if spec in SET_NAMES:
        return spec, object_set(spec)
    path = Path(spec)
    if path.is_dir():
        models = load_mesh_folder(path, skip_bad=True)
        if not models:
            raise DataError(f"{path}: no readable meshes")
        return path.name, models
    raise DataError(f"objects {spec!r}: not a set ({', '.join(SET_NAMES)}) nor a folder of meshes")


class _Workspace:
    """A scene and its gripper for one texture."""

    def __init__(self, config: ScenarioConfig, texture: str):
        from .gripper import Gripper, GripperConfig
        from .scene import GraspScene, PhysicsConfig, SceneConfig

        if config.profile == "fast":
            physics = PhysicsConfig(position_iterations=12, velocity_iterations=1)
            scene_config = SceneConfig(config.image_size, texture_id=texture, physics=physics)
            gripper_config = GripperConfig.fast()
        else:
            scene_config, gripper_config = SceneConfig(config.image_size, texture_id=texture), GripperConfig()
        self.texture = texture
        self.scene = GraspScene(scene_config)
        self.gripper = Gripper(self.scene, gripper_config)
        self.scene.observe()  # the first render compiles shaders: keep it out of the timed attempts

    def in_play(self) -> list:
        return [o for o in self.scene.objects if not o.body.kinematic]

    def clear(self):
        for obj in list(self.scene.objects):
            self.scene.remove_object(obj)

    def drop_lost(self) -> int:
        """Remove objects that left the workspace or the view; returns how many."""
        obs = self.scene.observe()
        lost = [o for o in self.in_play() if not self.scene.on_table(o) or obs.mask(o).sum() < MIN_VISIBLE]
        for obj in lost:
            self.scene.remove_object(obj)
        return len(lost)


_WARM_SCENE: list = []


def _keep_renderer_warm():
    """Keep one small scene alive for the process: SAPIEN recompiles its shaders (5–10 s here)
    whenever a scene is built after every earlier one was freed. Each run still gets fresh
    scenes, so its physics does not depend on what ran before it."""
    from .scene import GraspScene, SceneConfig

    if not _WARM_SCENE:
        _WARM_SCENE.append(GraspScene(SceneConfig(image_size=32)))


class ScenarioRun:
    """One policy through one scenario on one object set; keeps the attempts and rounds.

    ``on_attempt(attempt)`` is called after every attempt (progress bars); ``on_episode(episode)``
    receives an Episode per attempt — only then is the after-grasp image rendered. Seeds do not
    depend on the texture, so every texture starts each object from the same pose.
    """

    def __init__(self, policy: Policy, scenario: str, models: list[ObjectModel], set_name: str,
                 config: ScenarioConfig, on_attempt: Callable[[Attempt], None] | None = None,
                 on_episode: Callable[[Episode], None] | None = None):
        if scenario not in SCENARIOS:
            raise DataError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
        if not models:
            raise DataError(f"object set {set_name!r} is empty")
        self.policy, self.scenario, self.models, self.set_name, self.config = policy, scenario, models, set_name, config
        self.on_attempt, self.on_episode = on_attempt, on_episode
        self.attempts: list[Attempt] = []
        self.rounds: list[Round] = []
        self.replaced_lost = 0  # singular: re-placements because the object left the workspace
        self.setup_s = 0.0  # scene building, outside the timed attempts
        self.run_s = 0.0
        self._set_key = zlib.crc32(set_name.encode())
        self._episode_id = 0

    def run(self) -> "ScenarioRun":
        textures = self.config.textures if self.scenario == "texture" else ("grey",)
        for texture in textures:
            ws = self._workspace(texture)
            start = time.perf_counter()
            if self.scenario in ("singular", "texture"):
                self._singular(ws)
            else:
                for r in range(self.config.rounds):
                    self._round(ws, r)
            self.run_s += time.perf_counter() - start
        return self

    def _workspace(self, texture: str) -> _Workspace:
        start = time.perf_counter()
        _keep_renderer_warm()
        ws = _Workspace(self.config, texture)
        self.setup_s += time.perf_counter() - start
        return ws

    def _seed(self, *keys: int) -> list[int]:
        return [self.config.seed, self._set_key, *keys]

    # ------------------------------------------------------------------ singular

    def _singular(self, ws: _Workspace):
        c = self.config
        for i, model in enumerate(self.models):
            rng = np.random.default_rng(self._seed(i))
            self.policy.reset(self._seed(i, 1))
            scene = ws.scene
            obj = scene.set_object(model)
            scene.place_object(obj, rng)
            failures = 0
            for _ in range(c.grasps):
                obs = self._view_alone(ws, obj, rng)
                plan, plan_s = self._plan(obs)
                if plan is None:
                    raise DataError(f"policy {self.policy.name!r} made no plan for {model.id}, which is in view")
                outcome = self._execute(ws, obs, plan, plan_s, i, target=model.id)
                failures = 0 if outcome.success else failures + 1
                if outcome.success or failures >= c.replace_after_failures:
                    scene.place_object(obj, rng)
                    failures = 0
            scene.remove_object(obj)

    def _view_alone(self, ws: _Workspace, obj, rng: np.random.Generator) -> PolicyObservation:
        """The observation with ``obj`` in view, re-placing it if it has left the workspace."""
        for _ in range(4):
            if ws.scene.on_table(obj) and ws.scene.observe().mask(obj).sum() >= MIN_VISIBLE:
                return PolicyObservation.from_scene(ws.scene)
            self.replaced_lost += 1
            ws.scene.place_object(obj, rng)
        raise DataError(f"{obj.model.id}: not in view after 4 placements (larger than the workspace?)")

    # ------------------------------------------------------------------ multi-object rounds

    def _round(self, ws: _Workspace, r: int):
        c = self.config
        rng = np.random.default_rng(self._seed(zlib.crc32(self.scenario.encode()), r))
        self.policy.reset(self._seed(zlib.crc32(self.scenario.encode()), r, 1))
        isolated = self.scenario == "isolated"
        chosen = _instances(self.models, c.isolated_objects if isolated else c.clutter_objects, rng)
        if isolated:
            _place_apart(ws.scene, chosen, rng)
        else:
            _drop_pile(ws.scene, chosen, rng)
        ws.drop_lost()  # what rolled off while the scene was built was never placed
        placed = len(ws.in_play())
        budget = c.isolated_failures if isolated else c.clutter_failures
        outcomes: list[bool] = []
        removed = lost = 0
        ended = "empty"
        while True:
            lost += ws.drop_lost()
            if not ws.in_play():
                break
            if counted_failures(outcomes, consecutive=not isolated) >= budget:
                ended = "failures"
                break
            if len(outcomes) >= (placed + 1) * budget:  # unreachable while every success removes an object
                ended = "attempt_cap"
                break
            obs = PolicyObservation.from_scene(ws.scene)
            plan, plan_s = self._plan(obs)
            if plan is None:
                ended = "no_plan"
                break
            outcome = self._execute(ws, obs, plan, plan_s, r)
            outcomes.append(bool(outcome.success))
            if outcome.success:
                ws.scene.remove_object(next(o for o in ws.scene.objects if o.model.id == outcome.lifted))
                removed += 1
        self.rounds.append(Round(ws.texture, r, placed, removed, lost, len(outcomes), ended))
        ws.clear()

    # ------------------------------------------------------------------ one attempt

    def _plan(self, obs: PolicyObservation) -> tuple[GraspPlan | None, float]:
        start = time.perf_counter()
        plan = self.policy.plan(obs)
        return plan, time.perf_counter() - start

    def _execute(self, ws: _Workspace, obs: PolicyObservation, plan: GraspPlan, plan_s: float, index: int,
                 target: str | None = None) -> GraspOutcome:
        """Execute ``plan``, record the attempt (and its episode), return what the gripper felt."""
        h, w = obs.mask.shape
        if not (0 <= plan.u < w and 0 <= plan.v < h):
            raise DataError(f"policy {self.policy.name!r} planned pixel ({plan.u}, {plan.v}) "
                            f"outside the {w}x{h} image")
        nearest = _nearest_object(obs, plan.u, plan.v)
        in_play = ws.in_play()
        track = next((o for o in in_play if o.model.id == nearest), None)
        # the object the grasp aims at goes first: its pose is tracked over the trial for replay
        before = [o.record() for o in sorted(in_play, key=lambda o: o is not track)]
        start = time.perf_counter()
        outcome = ws.gripper.execute_grasp(plan.u, plan.v, plan.angle, track=track)
        grasp_s = time.perf_counter() - start
        object_id = base_id(target or (outcome.lifted if outcome.success else None) or nearest)
        attempt = Attempt(self.policy.name, self.scenario, self.set_name, object_id, bool(outcome.success),
                          outcome.reason, plan.u, plan.v, plan.angle, plan.angle_index, plan.score, ws.texture,
                          index, outcome.lifted, outcome.width, plan_s, grasp_s, plan.extras)
        self.attempts.append(attempt)
        if self.on_episode is not None:
            self.on_episode(self._episode(ws, obs, plan, outcome, before))
        if self.on_attempt is not None:
            self.on_attempt(attempt)
        return outcome

    def _episode(self, ws: _Workspace, obs: PolicyObservation, plan: GraspPlan, outcome: GraspOutcome,
                 objects: list) -> Episode:
        after = ws.scene.observe()
        in_play = [o for o in ws.scene.objects if not o.body.kinematic]
        post_mask = np.isin(after.seg, [o.seg_id for o in in_play])
        self._episode_id += 1
        return Episode(
            episode_id=self._episode_id - 1, shard=f"eval-{self.policy.name}-{self.scenario}-{self.set_name}",
            seed=self.config.seed, collector="eval", stamp_ns=time.time_ns(), objects=objects,
            camera=obs.camera,
            grasp=Grasp(plan.u, plan.v, plan.angle_index, plan.angle, outcome.world_point, outcome.approach_height,
                        outcome.width, outcome.success, outcome.reason),
            pre_rgb=obs.rgb, pre_mask=obs.mask, post_rgb=after.rgb, post_mask=post_mask, depth=obs.depth,
            trajectory=outcome.trajectory, workspace_size=ws.scene.config.workspace, texture_id=ws.texture,
            lighting_id=ws.scene.config.lighting_id)


# ---------------------------------------------------------------- building scenes


def _instances(models: list[ObjectModel], n: int, rng: np.random.Generator) -> list[ObjectModel]:
    """``n`` models drawn without repeats where the set allows; repeats get ids ``<id>#k``."""
    picks = rng.choice(len(models), size=n, replace=n > len(models))
    seen: dict[str, int] = {}
    out = []
    for k in picks:
        model = models[int(k)]
        seen[model.id] = seen.get(model.id, 0) + 1
        out.append(model if seen[model.id] == 1 else dataclasses.replace(model, id=f"{model.id}#{seen[model.id]}"))
    return out


def base_id(instance_id: str) -> str:
    """The model id of an instance id (``star5#2`` → ``star5``)."""
    return instance_id.split("#", 1)[0]


def _rotated(model: ObjectModel, rot: Rotation) -> tuple[np.ndarray, np.ndarray]:
    """Vertices turned by ``rot`` and their bounding-box centre (place_object centres the box on xy)."""
    pts = rot.apply(model.vertices)
    return pts, (pts.min(0) + pts.max(0)) / 2


def _place_apart(scene: GraspScene, models: list[ObjectModel], rng: np.random.Generator, res: float = 0.002):
    """Place the models (largest first) at random poses whose footprints stay ``_APART_GAP`` apart.

    Footprints are the convex hulls of the rotated meshes, rasterised at ``res``; the gap shrinks
    towards 0 while a model does not fit, and a model that never fits is placed anyway.
    """
    cfg = scene.config
    half = cfg.workspace / 2 - cfg.place_margin
    cells = int(round(cfg.workspace / res))
    occupied = np.zeros((cells, cells), np.uint8)
    order = sorted(models, key=lambda m: -float(np.prod(m.extents[:2])))
    tries = 200
    for model in order:
        obj = scene.add_object(model)
        rest = Rotation.from_quat(np.roll(model.rest_quat, -1))
        for k in range(tries):
            yaw = float(rng.uniform(-math.pi, math.pi))
            pts, centre = _rotated(model, Rotation.from_euler("z", yaw) * rest)
            foot = pts[:, :2] - centre[:2]
            room = np.maximum(half - (foot.max(0) - foot.min(0)) / 2, 0.0)
            xy = rng.uniform(-room, room)
            hull = cv2.convexHull(np.round((foot + xy + cfg.workspace / 2) / res).astype(np.int32))
            shape = np.zeros_like(occupied)
            cv2.fillConvexPoly(shape, hull, 1)
            gap_px = int(round(_APART_GAP * (1 - k / tries) / res))
            grown = cv2.dilate(shape, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * gap_px + 1,) * 2))
            if not (grown & occupied).any():
                break
        occupied |= shape
        scene.place_object(obj, rng, xy=tuple(xy), yaw=yaw, settle=False)
    scene.settle()


def _world_top(obj) -> float:
    p = obj.entity.pose
    return float((Rotation.from_quat(np.roll(p.q, -1)).apply(obj.model.vertices)[:, 2] + p.p[2]).max())


def _drop_pile(scene: GraspScene, models: list[ObjectModel], rng: np.random.Generator):
    """Drop the models one by one, in random 3-D orientations, into a box around the centre, then
    take the box away: the paper's "shaken in a box and emptied in a pile" (and VGN's pile scenes).

    Each falls from 1 cm above the current top of the pile and comes to rest before the next. The
    box is collision-only (never rendered) and is gone before the first image.
    """
    import sapien

    box = _pile_box(scene)
    for model in models:
        obj = scene.add_object(model)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)  # uniform on SO(3); (w, x, y, z)
        pts, centre = _rotated(model, Rotation.from_quat(np.roll(q, -1)))
        room = np.maximum(_PILE_BOX_HALF - 0.002 - (pts.max(0) - pts.min(0))[:2] / 2, 0.0)  # inside the walls
        xy = rng.uniform(-room, room)
        top = max([_world_top(o) for o in scene.objects if not o.body.kinematic] + [0.0])
        pos = [xy[0] - centre[0], xy[1] - centre[1], top + 0.01 - pts[:, 2].min()]
        obj.body.kinematic = False
        obj.entity.set_pose(sapien.Pose(pos, q))
        obj.body.set_linear_velocity([0, 0, 0])
        obj.body.set_angular_velocity([0, 0, 0])
        scene.touch()
        scene.settle(max_s=0.6)
    scene.sim.remove_entity(box)
    scene.touch()
    scene.settle(max_s=1.5)


def _pile_box(scene: GraspScene, height: float = 0.3, wall: float = 0.01):
    """Four static walls around a square of side 2·_PILE_BOX_HALF at the workspace centre."""
    import sapien

    builder = scene.sim.create_actor_builder()
    h = _PILE_BOX_HALF + wall / 2
    for x, y, sx, sy in ((h, 0, wall, 2 * h), (-h, 0, wall, 2 * h), (0, h, 2 * h, wall), (0, -h, 2 * h, wall)):
        builder.add_box_collision(sapien.Pose([x, y, height / 2]), [sx / 2 + wall / 2, sy / 2 + wall / 2, height / 2],
                                  material=scene.object_material)
    return builder.build_static("pile_box")


def _nearest_object(obs: PolicyObservation, u: int, v: int) -> str:
    """The object under (u, v), else the one with the nearest visible pixel, else ''."""
    under = obs.object_at(u, v)
    if under is not None:
        return under
    best, best_d = "", math.inf
    for obj_id, m in obs.masks.items():
        vs, us = np.nonzero(m)
        if len(us):
            d = float(np.min((us - u) ** 2 + (vs - v) ** 2))
            if d < best_d:
                best, best_d = obj_id, d
    return best
