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

An object that cannot be brought into view (:func:`mgrobot.sim.layouts.keep_in_view`: fresh random
rests, then broadest side down) costs that attempt, which is not made: it is counted per object in
``ScenarioRun.unplaceable`` (with the reason in ``unplaceable_why``), outside the success rate's
attempts, and the run goes on.

``sensor`` names the camera every policy observes through (:data:`mgrobot.sim.sensor.SENSORS`):
``ideal`` (the rendered images and the simulator's masks) or ``realistic`` (noisy depth and colour,
masks segmented from that depth); an oracle policy (:attr:`~mgrobot.policy.Policy.oracle`)
always gets the ideal view. Which object an attempt counts under, and the masks recorded in its
episode, come from the simulator either way: they are the judge, not the policy's perception.

``rest`` says how singular and isolated objects come to lie (:meth:`mgrobot.sim.scene.GraspScene.place_object`):
dropped from a random 3-D orientation and settled (the default, the paper's "random pose"), or
broadest side down; clutter piles are dropped in random orientations either way.

Sets smaller than a round's object count are drawn with repeats; a repeated model gets the
instance id ``<id>#2`` in the scene, and its attempts count under the model's id. Every attempt
yields an :class:`Attempt` record and, when asked for, an :class:`mgdata.records.Episode`
(collector "eval") for MCAP logging. Seeds derive from (seed, set, object or round) — not from
the policy or the texture — so every policy and texture meets the same first scene of each
object and round.

SAPIEN is imported where a scene is built, so the CLI can define ``metagrasp evaluate`` from this
module's names without starting the simulator.
"""

from __future__ import annotations

import dataclasses
import math
import time
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from mgdata.errors import DataError
from mgdata.records import Episode

from mgmodel.choices import TTA

from mgrobot.errors import FieldError
from mgrobot.policy import RULES, GraspPlan, Policy, PolicyObservation
from mgrobot.sim.constants import PROFILES, RESTS, TEXTURES
from mgrobot.sim.randomize import parse_randomize, randomize
from mgrobot.sim.sensor import SENSORS, Sensor, sensor_model
from mgrobot.sim.layouts import (Unplaceable, base_id, clear, drop_pile, instances, keep_in_view, place_apart,
                                 remove_lost)
from mgrobot.sim.trial import grasp_episode

if TYPE_CHECKING:
    from mgrobot.sim.gripper import GraspOutcome
    from mgrobot.sim.objects import ObjectModel

__all__ = ["SCENARIOS", "UNSEEN_TEXTURES", "Attempt", "Round", "ScenarioConfig", "ScenarioRun", "Workspace",
           "counted_failures"]

SCENARIOS = ("singular", "isolated", "clutter", "texture")
UNSEEN_TEXTURES = ("checker", "wood", "cloth")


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
    rest: str = "random"  # objects dropped from a random orientation and settled, or "broadest" side down
    randomize: str = "none"  # domain randomization per attempt (mgrobot.sim.randomize); the paper's scenes: none
    tta: str = "none"  # the network policies' test-time augmentation (mgmodel.choices.TTA); the paper's: none
    rule: str = "argmax"  # the network policies' decision rule over the 16 maps (mgrobot.policy.RULES); paper: argmax
    sensor: str = "realistic"  # the camera the policies observe through (mgrobot.sim.sensor.SENSORS)

    def __post_init__(self):
        object.__setattr__(self, "textures", tuple(self.textures))
        for name in ("grasps", "replace_after_failures", "rounds", "isolated_objects", "isolated_failures",
                     "clutter_objects", "clutter_failures"):
            if getattr(self, name) < 1:
                raise FieldError(name, f"must be ≥ 1, got {getattr(self, name)}")
        if self.image_size < 32:
            raise FieldError("image_size", f"must be ≥ 32, got {self.image_size}")
        if self.profile not in PROFILES:
            raise FieldError("profile", f"{self.profile!r} is not one of {', '.join(PROFILES)}")
        if self.seed < 0:
            raise FieldError("seed", f"must be ≥ 0, got {self.seed}")
        if self.rest not in RESTS:
            raise FieldError("rest", f"{self.rest!r} is not one of {', '.join(RESTS)}")
        parse_randomize(self.randomize)
        if self.tta not in TTA:
            raise FieldError("tta", f"{self.tta!r} is not one of {', '.join(TTA)}")
        if self.rule not in RULES:
            raise FieldError("rule", f"{self.rule!r} is not one of {', '.join(RULES)}")
        if self.sensor not in SENSORS:
            raise FieldError("sensor", f"{self.sensor!r} is not one of {', '.join(SENSORS)}")
        bad = [t for t in self.textures if t not in TEXTURES]
        if bad or not self.textures:
            raise FieldError("textures", f"{bad or 'none'} not among {', '.join(TEXTURES)}")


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


class Workspace:
    """A scene and its gripper for one texture."""

    def __init__(self, config: ScenarioConfig, texture: str):
        from mgrobot.sim.gripper import build_workspace

        self.texture = texture
        self.scene, self.gripper = build_workspace(config.image_size, config.profile, texture, config.rest)
        self.scene.observe()  # the first render compiles shaders: keep it out of the timed attempts

    def in_play(self) -> list:
        return self.scene.in_play()

    def clear(self):
        clear(self.scene)

    def drop_lost(self) -> int:
        """Remove objects that left the workspace or the view; returns how many."""
        return remove_lost(self.scene)


_WARM_SCENE: list = []


def _keep_renderer_warm():
    """Keep one small scene alive for the process: SAPIEN recompiles its shaders (5–10 s here)
    whenever a scene is built after every earlier one was freed. Each run still gets fresh
    scenes, so its physics does not depend on what ran before it."""
    from mgrobot.sim.scene import GraspScene, SceneConfig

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
        self.unplaceable: dict[str, int] = {}  # singular: attempts not made, per object, as it never came into view
        self.unplaceable_why: dict[str, str] = {}  # the last such object's reason, per object
        self.drops = self.rest_fallbacks = 0  # rest "random": drops, and those re-placed broadest side down
        self.setup_s = 0.0  # scene building, outside the timed attempts
        self.run_s = 0.0
        self._set_key = zlib.crc32(set_name.encode())
        self._knobs = parse_randomize(config.randomize)
        self._sensor = Sensor(sensor_model(config.sensor))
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
            self.drops += ws.scene.stats.drops
            self.rest_fallbacks += ws.scene.stats.rest_fallbacks
        return self

    def _workspace(self, texture: str) -> Workspace:
        start = time.perf_counter()
        _keep_renderer_warm()
        ws = Workspace(self.config, texture)
        self.setup_s += time.perf_counter() - start
        return ws

    def _seed(self, *keys: int) -> list[int]:
        return [self.config.seed, self._set_key, *keys]

    # ------------------------------------------------------------------ singular

    def _singular(self, ws: Workspace):
        c = self.config
        for i, model in enumerate(self.models):
            rng = np.random.default_rng(self._seed(i))
            self.policy.reset(self._seed(i, 1))
            self._sensor.reset(self._seed(i, 3))
            scene = ws.scene
            obj = scene.set_object(model)
            scene.place_object(obj, rng)
            knob_rng = np.random.default_rng(self._seed(i, 2))
            failures = 0
            for _ in range(c.grasps):
                self._randomize(ws, knob_rng)
                try:
                    obs = self._view_alone(ws, obj, rng)
                except Unplaceable as e:
                    self.unplaceable[model.id] = self.unplaceable.get(model.id, 0) + 1
                    self.unplaceable_why[model.id] = str(e)
                    failures = 0
                    continue
                plan, plan_s = self._plan(obs)
                if plan is None:
                    raise DataError(f"policy {self.policy.name!r} made no plan for {model.id}, which is in view")
                outcome = self._execute(ws, obs, plan, plan_s, i, target=model.id)
                failures = 0 if outcome.success else failures + 1
                if outcome.success or failures >= c.replace_after_failures:
                    scene.place_object(obj, rng)
                    failures = 0
            scene.remove_object(obj)

    def _randomize(self, ws: Workspace, knob_rng: np.random.Generator):
        """``--randomize``: fresh values before each attempt, from their own stream so the scenes stay
        those of an unrandomized run; the texture scenario keeps its table."""
        randomize(ws.scene, self._knobs, knob_rng, table=self.scenario != "texture")

    def _view_alone(self, ws: Workspace, obj, rng: np.random.Generator) -> PolicyObservation:
        """The observation with ``obj`` in view, re-placing it if it has left the workspace."""
        _, replaced = keep_in_view(ws.scene, obj, rng)
        self.replaced_lost += replaced
        return self._observe(ws)

    def _observe(self, ws: Workspace) -> PolicyObservation:
        return PolicyObservation.from_scene(ws.scene, None if self.policy.oracle else self._sensor)

    # ------------------------------------------------------------------ multi-object rounds

    def _round(self, ws: Workspace, r: int):
        c = self.config
        rng = np.random.default_rng(self._seed(zlib.crc32(self.scenario.encode()), r))
        self.policy.reset(self._seed(zlib.crc32(self.scenario.encode()), r, 1))
        self._sensor.reset(self._seed(zlib.crc32(self.scenario.encode()), r, 3))
        knob_rng = np.random.default_rng(self._seed(zlib.crc32(self.scenario.encode()), r, 2))
        isolated = self.scenario == "isolated"
        chosen = instances(self.models, c.isolated_objects if isolated else c.clutter_objects, rng)
        if isolated:
            place_apart(ws.scene, chosen, rng)
        else:
            drop_pile(ws.scene, chosen, rng)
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
            self._randomize(ws, knob_rng)
            obs = self._observe(ws)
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

    def _execute(self, ws: Workspace, obs: PolicyObservation, plan: GraspPlan, plan_s: float, index: int,
                 target: str | None = None) -> GraspOutcome:
        """Execute ``plan``, record the attempt (and its episode), return what the gripper felt."""
        h, w = obs.mask.shape
        if not (0 <= plan.u < w and 0 <= plan.v < h):
            raise DataError(f"policy {self.policy.name!r} planned pixel ({plan.u}, {plan.v}) "
                            f"outside the {w}x{h} image")
        in_play = ws.in_play()
        seen = ws.scene.observe()
        truth = {o.model.id: seen.mask(o) for o in in_play}  # the simulator's masks: the judge's, not the policy's
        nearest = _nearest_object(truth, plan.u, plan.v)
        track = next((o for o in in_play if o.model.id == nearest), None)
        before = ws.scene.records(first=track)  # the aimed-at object first: its pose is tracked for replay
        start = time.perf_counter()
        outcome = ws.gripper.execute_grasp(plan.u, plan.v, plan.angle, track=track)
        grasp_s = time.perf_counter() - start
        object_id = base_id(target or (outcome.lifted if outcome.success else None) or nearest)
        attempt = Attempt(self.policy.name, self.scenario, self.set_name, object_id, bool(outcome.success),
                          outcome.reason, plan.u, plan.v, plan.angle, plan.angle_index, plan.score, ws.texture,
                          index, outcome.lifted, outcome.width, plan_s, grasp_s, plan.extras)
        self.attempts.append(attempt)
        self.policy.feedback(obs, plan, bool(outcome.success))
        if self.on_episode is not None:
            self.on_episode(self._episode(ws, obs, plan, outcome, before, seen.mask()))
        if self.on_attempt is not None:
            self.on_attempt(attempt)
        return outcome

    def _episode(self, ws: Workspace, obs: PolicyObservation, plan: GraspPlan, outcome: GraspOutcome,
                 objects: list, pre_mask: np.ndarray) -> Episode:
        after = ws.scene.observe()
        post_mask = np.isin(after.seg, [o.seg_id for o in ws.in_play()])
        self._episode_id += 1
        model = SENSORS["ideal"] if self.policy.oracle else self._sensor.model
        # the post view through the same camera, from its own stream: recording changes no frame a policy sees
        post_rgb = Sensor(model, self._seed(self._episode_id, 4)).capture_colour(after.rgb)
        episode = grasp_episode(ws.scene, outcome, plan.u, plan.v, plan.angle_index, plan.angle, objects=objects,
                                pre_rgb=obs.rgb, pre_mask=pre_mask, post_rgb=post_rgb, post_mask=post_mask,
                                episode_id=self._episode_id - 1,
                                shard=f"eval-{self.policy.name}-{self.scenario}-{self.set_name}",
                                seed=self.config.seed, collector="eval",
                                depth=obs.depth if obs.raw_depth is None else obs.raw_depth)
        return dataclasses.replace(episode, sensor=model.to_dict())


def _nearest_object(masks: dict[str, np.ndarray], u: int, v: int) -> str:
    """The object of ``masks`` under (u, v), else the one with the nearest visible pixel, else ''."""
    under = next((obj_id for obj_id, m in masks.items() if m[v, u]), None)
    if under is not None:
        return under
    best, best_d = "", math.inf
    for obj_id, m in masks.items():
        vs, us = np.nonzero(m)
        if len(us):
            d = float(np.min((us - u) ** 2 + (vs - v) ** 2))
            if d < best_d:
                best, best_d = obj_id, d
    return best
