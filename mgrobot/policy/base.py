"""What every policy shares: the observation it sees, the plan it returns, and the base class.

A policy sees only what a real robot's camera gives it (:class:`PolicyObservation`: colour,
depth, camera, and the object masks a perception stack makes of them) and returns a
:class:`GraspPlan` — a pixel (u, v) and an image angle from the 16 bins, closing along
(cos angle, sin angle) as in :mod:`mgrobot.sim.antipodal` and :mod:`mgmodel.infer`. It never
touches the simulator, so the same policy object could drive a real arm.

What the observation holds depends on the sensor it is made with
(:meth:`PolicyObservation.from_scene`): under a realistic sensor (:mod:`mgrobot.sim.sensor`) the
colour and depth are the sensor's and the masks are segments of that depth
(:mod:`mgrobot.policy.perception`), named ``segment-k``, with no trace of the simulator's
segmentation; under the ideal one they are the renderer's images and the simulator's masks by object id.

Every policy is seeded, and :meth:`Policy.reset` re-seeds it, so a scenario can give each object
its own stream and two policies see the same sequence of scenes.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mgdata.episode.records import N_ANGLES, Camera, angle_of_index

from mgrobot.policy.perception import segment
from mgrobot.sim.camera import height_map, metres_per_pixel, pixel_to_world
from mgrobot.sim.sensor import Sensor, sensor_model

__all__ = ["GraspPlan", "Policy", "PolicyObservation", "sensor_seen"]


def sensor_seen(sensor: str, oracle: bool) -> str:
    """The sensor (a name of :data:`mgrobot.sim.sensor.SENSORS`) a policy's run sees through when
    ``sensor`` is the configured one: ``ideal`` for an oracle, which reads the simulator's exact images
    and masks whatever the camera, else ``sensor``. The one place that is decided: observations,
    recorded episodes and every result's ``sensor`` follow it (:meth:`Policy.sensor_for`)."""
    return "ideal" if oracle else sensor


@dataclass
class PolicyObservation:
    """What a policy may look at: one top-down view and its perception.

    ``masks`` maps each perceived object (a segment of the sensor's depth, or under the ideal
    sensor each object in play by its id) to its visible pixels; ``mask`` is their union.
    ``pixel_to_world(u, v, depth=None)`` back-projects a pixel (onto the table plane without depth).
    """

    rgb: np.ndarray
    depth: np.ndarray
    masks: dict[str, np.ndarray]
    mask: np.ndarray
    camera: Camera
    metres_per_pixel: float
    pixel_to_world: Callable[..., np.ndarray]
    heights: np.ndarray | None = None  # height over the table of what each pixel sees (m)
    #: The depth as the sensor returned it (m along the optical axis, 0 where it gave none), before
    #: perception filled its holes; under the ideal sensor the rendered depth (None: not given).
    raw_depth: np.ndarray | None = None

    @classmethod
    def from_scene(cls, scene, sensor: Sensor | None = None) -> "PolicyObservation":
        """The current view of a :class:`mgrobot.sim.scene.GraspScene` through ``sensor``.

        A realistic sensor gives its noisy colour and depth (holes filled, :func:`segment`), and
        masks segmented from that depth; None or the ideal sensor: the rendered images and the
        simulator's masks of the objects in play (parked ones excluded) — the oracle.
        """
        obs = scene.observe()
        camera = scene.camera_record()
        to_world = functools.partial(pixel_to_world, camera)
        if sensor is not None and not sensor.ideal:
            rgb, depth = sensor.capture(obs.rgb, obs.depth, camera.K)
            seen = segment(depth, camera.K, rgb=rgb)
            return cls(rgb, seen.depth, seen.masks, seen.mask, camera, metres_per_pixel(camera), to_world,
                       seen.heights, depth)
        masks = {o.model.id: obs.mask(o) for o in scene.in_play()}
        union = np.zeros(obs.seg.shape, bool)
        for m in masks.values():
            union |= m
        return cls(obs.rgb, obs.depth, masks, union, camera, metres_per_pixel(camera), to_world,
                   height_map(camera, obs.depth), obs.depth)

    def height_map(self) -> np.ndarray:
        """``heights``, or where none were given the camera's (:func:`mgrobot.sim.camera.height_map`)."""
        if self.heights is None:
            self.heights = height_map(self.camera, self.depth)
        return self.heights

    def object_at(self, u: int, v: int) -> str | None:
        """Name of the perceived object at pixel (u, v) (a key of ``masks``), None on the table."""
        for obj_id, m in self.masks.items():
            if m[v, u]:
                return obj_id
        return None

    def world_point(self, u: int, v: int) -> np.ndarray:
        """The surface point seen at (u, v): depth on an object, the table plane elsewhere."""
        return self.pixel_to_world(u, v, float(self.depth[v, u]) if self.mask[v, u] else None)


@dataclass
class GraspPlan:
    """A grasp at pixel (u, v) closing along image angle ``angle`` (one of the 16 bins).

    ``score`` is the policy's own confidence (probability, antipodal quality, or 0 for random);
    ``extras`` holds JSON-friendly details of how it was chosen.
    """

    u: int
    v: int
    angle: float
    score: float
    extras: dict = field(default_factory=dict)

    @property
    def angle_index(self) -> int:
        return int(round(self.angle / (2 * math.pi / N_ANGLES))) % N_ANGLES


class Policy:
    """Base class: ``plan(obs)`` → :class:`GraspPlan`, or None when there is nothing to grasp."""

    name = "policy"
    oracle = False  # True: plans on the simulator's exact images and masks, whatever the sensor

    def __init__(self, seed: int | list[int] = 0):
        self.reset(seed)

    def reset(self, seed: int | list[int]) -> None:
        self.rng = np.random.default_rng(seed)

    def sensor_for(self, sensor: Sensor) -> Sensor:
        """The camera this policy's observations are made with when ``sensor`` is configured
        (:func:`sensor_seen`): ``sensor`` itself, so the frame it sees is the one that stream records,
        or for an oracle an ideal one."""
        name = sensor_seen(sensor.model.name, self.oracle)
        return sensor if name == sensor.model.name else Sensor(sensor_model(name))

    def plan(self, obs: PolicyObservation) -> GraspPlan | None:
        raise NotImplementedError

    def feedback(self, obs: PolicyObservation, plan: GraspPlan, success: bool) -> None:
        """How ``plan``, made on ``obs``, went. Stateless policies ignore it."""

    def random_grasp(self, us: np.ndarray, vs: np.ndarray, score: float = 0.0, extras: dict | None = None) -> GraspPlan:
        """One of the pixels (us, vs) at one of the 16 angles, uniformly at random (the collector's rule)."""
        k = int(self.rng.integers(len(us)))
        index = int(self.rng.integers(N_ANGLES))
        return GraspPlan(int(us[k]), int(vs[k]), angle_of_index(index), score, extras or {})
