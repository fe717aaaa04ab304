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
attempts, and the run goes on. A policy that finds nothing to grasp in a realistic sensor's view of
objects in view has missed them: that is a failed attempt, reason ``unseen``, with nothing executed,
which in a multi-object round counts against its failure budget (and under no object: ``object_id``
''). Under the ideal view, or for an oracle, it is the policy's bug: an error in singular and texture,
the end of a multi-object round (``no_plan``).

``sensor`` names the camera every policy observes through (:data:`mgrobot.sim.sensor.SENSORS`):
``ideal`` (the rendered images and the simulator's masks) or ``realistic`` (noisy depth and colour,
masks segmented from that depth); an oracle policy (:attr:`~mgrobot.policy.Policy.oracle`)
always gets the ideal view (:meth:`~mgrobot.policy.Policy.sensor_for` decides). Which object an
attempt counts under, and the masks recorded in its episode, come from the simulator either way:
they are the judge, not the policy's perception.

``rest`` says how singular and isolated objects come to lie (:func:`mgrobot.sim.layouts.place_object`):
dropped from a random 3-D orientation and settled (the default, the paper's "random pose"), or
broadest side down; clutter piles are dropped in random orientations either way.

Sets smaller than a round's object count are drawn with repeats; a repeated model gets the
instance id ``<id>#2`` in the scene, and its attempts count under the model's id. Every attempt
yields an :class:`Attempt` record and, when asked for, an :class:`mgdata.episode.records.Episode`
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
from mgdata.options import IMAGE_SIZE, IMAGE_SIZES, option, problems
from mgdata.episode.records import Episode

from mgmodel.choices import TTA

from mgrobot.errors import FieldError
from mgrobot.options import COLLISION_HELP, PROCEDURAL_HELP, RANDOMIZE_HELP, REST_HELP, UNITS_HELP
from mgrobot.policy import RULES, GraspPlan, NetworkPolicy, Policy, PolicyObservation, policy_names
from mgrobot.sim.constants import COLLISIONS, PROFILES, RESTS, SET_NAMES, TEXTURES, UNITS
from mgrobot.sim.randomize import parse_randomize, randomize
from mgrobot.sim.sensor import SENSORS, Sensor, sensor_model
from mgrobot.sim.layouts import (Unplaceable, base_id, clear, drop_pile, instances, keep_in_view, place_apart,
                                 place_object, remove_lost)
from mgrobot.sim.trial import grasp_episode

if TYPE_CHECKING:
    from mgrobot.sim.gripper import GraspOutcome
    from mgrobot.sim.objects import ObjectModel

__all__ = ["SCENARIOS", "UNSEEN_TEXTURES", "Attempt", "EvaluationRun", "Round", "ScenarioConfig", "ScenarioRun",
           "Workspace",
           "counted_failures"]

SCENARIOS = ("singular", "isolated", "clutter", "texture")
UNSEEN_TEXTURES = ("checker", "wood", "cloth")


@dataclass(frozen=True)
class ScenarioConfig:
    """How every scenario of an evaluation runs; each field declares its ``evaluate`` flag
    (:func:`mgdata.options.option`), the round budgets without one."""

    grasps: int = option(20, metavar="N", low=1, help="singular/texture: attempts per object (the paper's 20)")
    replace_after_failures: int = option(3, low=1, cli=False, help="failures in a row that re-place an object")
    rounds: int = option(10, metavar="N", low=1, help="isolated/clutter: rounds (the paper's 10)")
    isolated_objects: int = option(6, low=1, cli=False, help="objects of an isolated round")
    isolated_failures: int = option(6, low=1, cli=False, help="failures that end an isolated round")
    clutter_objects: int = option(10, low=1, cli=False, help="objects of a clutter pile")
    clutter_failures: int = option(2, low=1, cli=False, help="failures in a row that end a clutter round")
    textures: tuple[str, ...] = option(UNSEEN_TEXTURES, nargs="+", choices=TEXTURES, metavar="TEXTURE",
                                       help="texture scenario: workspace textures")
    image_size: int = option(IMAGE_SIZE, metavar="PX", low=IMAGE_SIZES[0], high=IMAGE_SIZES[1],
                             default_text=f"the network checkpoint's input size, else {IMAGE_SIZE}",
                             help="square image side")
    profile: str = option("default", choices=PROFILES, help="physics and motion profile")
    seed: int = option(0, metavar="S", low=0, help="seed of scenes and policies")
    rest: str = option("random", choices=RESTS, help=REST_HELP)
    randomize: str = option("none", metavar="PROFILE", default_text="none: the paper's evaluation scenes",
                            help=RANDOMIZE_HELP)
    tta: str = option("none", choices=TTA,
                      help="network/mag test-time augmentation: none (the paper's argmax over the 16 maps) or "
                           "flip: each rotated image also upside down, the two maps averaged (twice the "
                           "inference; steadier grasps, README Evaluation)")
    rule: str = option("argmax", choices=RULES,
                       help="network/mag decision rule over the 16 maps: argmax (the paper's eq. 1: the most "
                            "graspable of every grasp) or clear: the most graspable one centred on a perceived "
                            f"object whose open fingers come down on none, with a {NetworkPolicy.clear_margin_px} px "
                            "margin for the rim a depth edge loses, and not beyond the image (the antipodal "
                            "baseline's finger footprint), "
                            "or ranked: the antipodal baseline's feasible grasps with fingers clear, the network "
                            "choosing among them (Dex-Net's candidate-and-rank; README Evaluation)")
    sensor: str = option("realistic", choices=SENSORS,
                         help="the camera every policy sees through: realistic (a structured-light RGB-D camera's "
                              "noisy, holed depth and noisy colour, object masks segmented from that depth and "
                              "colour; mgrobot.sim.sensor) or ideal (the rendered images and the simulator's object "
                              "masks); antipodal-oracle always sees the ideal view")

    def __post_init__(self):
        object.__setattr__(self, "textures", tuple(self.textures))
        for name, problem in problems(self):  # bounds and choices, as declared above
            raise FieldError(name, problem)
        if not self.textures:
            raise FieldError("textures", f"none given; choose among {', '.join(TEXTURES)}")
        parse_randomize(self.randomize)


@dataclass(frozen=True)
class EvaluationRun:
    """What ``metagrasp evaluate`` runs beside its scenarios' config: which policies (and their
    checkpoints, ``POLICY=PATH``), scenarios and object sets."""

    policy: tuple[str, ...] = option((), nargs="+", choices=policy_names, metavar="POLICY",
                                     help=f"one or more of {', '.join(policy_names())} (required, here or in "
                                          "--config)")
    checkpoint: tuple[str, ...] = option((), action="append", metavar="[POLICY=]PATH",
                                         help="checkpoint for network/mag ('pretrained': the shipped network of "
                                              "its arch); a plain PATH serves every network policy listed, "
                                              "POLICY=PATH only that one (repeat the flag)")
    scenario: tuple[str, ...] = option(("singular",), nargs="+", choices=SCENARIOS, metavar="SCENARIO",
                                       help=f"one or more of {', '.join(SCENARIOS)}")
    objects: tuple[str, ...] = option(("household",), nargs="+", metavar="SET|DIR",
                                      help=f"embedded object sets ({', '.join(SET_NAMES)}), {PROCEDURAL_HELP}, or "
                                           "folders of .obj/.stl/.glb meshes")
    units: str = option("auto", choices=UNITS, help=UNITS_HELP)
    collision: str = option("auto", choices=COLLISIONS, help=COLLISION_HELP)

    def __post_init__(self):
        for name, value in vars(self).items():
            object.__setattr__(self, name, tuple(value) if isinstance(value, list) else value)
        for name, problem in problems(self):
            raise FieldError(name, problem)
        if not self.policy:
            raise FieldError("policy", "give one or more policies")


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
        self._sensor = policy.sensor_for(Sensor(sensor_model(config.sensor)))  # the camera the policy sees through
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
            place_object(scene, obj, rng)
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
                if plan is None and self._sensor.ideal:
                    raise DataError(f"policy {self.policy.name!r} made no plan for {model.id}, which is in view")
                if plan is None:  # the sensor's view showed it nothing to grasp: a miss, as on a robot
                    success = self._unseen(ws, plan_s, i, model.id)
                else:
                    success = bool(self._execute(ws, obs, plan, plan_s, i, target=model.id).success)
                failures = 0 if success else failures + 1
                if success or failures >= c.replace_after_failures:
                    place_object(scene, obj, rng)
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
        return PolicyObservation.from_scene(ws.scene, self._sensor)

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
            if plan is None and self._sensor.ideal:
                ended = "no_plan"
                break
            if plan is None:  # the sensor's view showed it nothing to grasp: a miss, against the budget
                outcomes.append(self._unseen(ws, plan_s, r))
                continue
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

    def _unseen(self, ws: Workspace, plan_s: float, index: int, target: str = "") -> bool:
        """Record a failed attempt, reason ``unseen``, where the policy found nothing to grasp in the sensor's
        view of objects the simulator has in view (perception missed them); nothing is executed. ``target``:
        the object alone in the scene, '' in a multi-object round (no grasp points at one)."""
        attempt = Attempt(self.policy.name, self.scenario, self.set_name, base_id(target), False, "unseen", -1, -1,
                          0.0, 0, 0.0, ws.texture, index, None, 0.0, plan_s, 0.0)
        self.attempts.append(attempt)
        if self.on_attempt is not None:
            self.on_attempt(attempt)
        return False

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
        model = self._sensor.model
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
