"""An RG2-like parallel-jaw gripper and one physical grasp attempt.

The gripper is a fixed-root articulation teleported above each grasp: a prismatic palm joint
moves it vertically under a stiff PD drive, and two prismatic fingers close under a force-limited
velocity drive (a constant grip force once blocked), kept symmetric by a fixed tendon. The lift
is simulated physically — the object is never parented to the gripper — so a weak or slanted
grasp can slip, and closing can turn the object toward an antipodal pose (the corrective effect).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import sapien
import sapien.physx as physx

from mgdata.episode.records import Trajectory

from mgrobot.sim.antipodal import chord, fingertip_height
from mgrobot.sim.camera import height_map, metres_per_pixel, pixel_to_world
from mgrobot.sim.constants import (DEPTH_FRACTION, FINGER_THICKNESS, GRASP_DEPTH, MAX_OPENING, MIN_GAP,
                                   MIN_TIP_HEIGHT, PAD_WIDTH)
from mgrobot.sim.scene import GraspScene, Observation

_Q_DOWN = [math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0]  # joint x axis → world −z


@dataclass(frozen=True)
class GripperConfig:
    """Geometry, drives and the motion of one attempt (speeds m/s, durations s)."""

    max_opening: float = MAX_OPENING
    min_gap: float = MIN_GAP  # success needs the finger gap strictly inside (min_gap, max_opening)
    pad_width: float = PAD_WIDTH  # finger pad extent across the closing direction
    finger_length: float = 0.06
    finger_thickness: float = FINGER_THICKNESS
    palm_size: tuple[float, float, float] = (0.11, 0.035, 0.03)
    grip_force: float = 20.0
    finger_damping: float = 1e3
    close_speed: float = 0.1
    lift_stiffness: float = 1e5
    lift_damping: float = 2e3
    lift_force: float = 200.0  # a huge limit would push the fingers through objects
    clearance: float = 0.03  # start this far above the highest point under the gripper
    grasp_depth: float = GRASP_DEPTH  # fingertips go at most this far below the top (of the 6 cm fingers) ...
    depth_fraction: float = DEPTH_FRACTION  # ... and at most this fraction of the object's height
    min_tip_height: float = MIN_TIP_HEIGHT
    descend_speed: float = 0.25
    lift_height: float = 0.15
    lift_speed: float = 0.25
    hold_s: float = 0.3
    raise_fraction: float = 0.5  # "lifted" = raised by more than this fraction of lift_height
    blocked_error: float = 0.003  # palm tracking error that means a finger landed on something
    place_clearance: float = 0.005
    record_every: int = 12  # trajectory samples every 12 steps (20 Hz at 1/240 s): enough to replay, small JSON
    home: tuple[float, float, float] = (1.0, 0.0, 0.3)  # out of the camera's view

    @classmethod
    def fast(cls, **overrides) -> "GripperConfig":
        """The quicker motion profile of docs/DESIGN.md §5 (≈ 30 % less physics per trial)."""
        return replace(cls(descend_speed=0.5, lift_height=0.10, lift_speed=0.5, hold_s=0.15), **overrides)


def build_workspace(image_size: int, profile: str = "default",
                    texture_id: str = "grey", rest: str = "broadest") -> tuple[GraspScene, "Gripper"]:
    """A scene and its gripper for a physics and motion profile: "default", or "fast" (fewer
    solver iterations and :meth:`GripperConfig.fast` motions, docs/DESIGN.md §5); ``rest`` is how
    :func:`mgrobot.sim.layouts.place_object` lays objects down (:data:`mgrobot.sim.constants.RESTS`)."""
    from mgrobot.sim.scene import PhysicsConfig, SceneConfig

    if profile == "fast":
        physics = PhysicsConfig(position_iterations=12, velocity_iterations=1)
        scene = GraspScene(SceneConfig(image_size, texture_id=texture_id, physics=physics, rest=rest))
        return scene, Gripper(scene, GripperConfig.fast())
    scene = GraspScene(SceneConfig(image_size, texture_id=texture_id, rest=rest))
    return scene, Gripper(scene, GripperConfig())


@dataclass
class GraspOutcome:
    success: bool
    reason: str  # ok | blocked | empty | slipped | too_wide
    width: float  # finger gap after closing (m); max_opening if they never closed
    world_point: np.ndarray  # fingertip centre at the grasp (x, y, z)
    approach_height: float  # fingertip height where the descent started (m)
    trajectory: Trajectory = field(default_factory=Trajectory)
    lifted: str | None = None  # id of the object that was raised
    steps: int = 0  # physics steps the attempt took, retreat and settling included


class Gripper:
    def __init__(self, scene: GraspScene, config: GripperConfig = GripperConfig()):
        self.scene, self.config = scene, config
        self.art = self._build()
        self.lift_joint, self.left_joint, self.right_joint = self.art.get_active_joints()
        self.palm = self.lift_joint.child_link
        self.lift_joint.set_drive_property(config.lift_stiffness, config.lift_damping, config.lift_force)
        for j in (self.left_joint, self.right_joint):
            j.set_drive_property(0.0, config.finger_damping, config.grip_force)
        self.art.create_fixed_tendon([self.palm, self.left_joint.child_link, self.right_joint.child_link],
                                     [0.0, -1.0, 1.0], [0.0, -1.0, 1.0], rest_length=0.0, stiffness=1e5)
        for link in self.art.links:
            link.disable_gravity = True
        physics = scene.config.physics
        self.art.set_solver_position_iterations(physics.position_iterations)
        self.art.set_solver_velocity_iterations(physics.velocity_iterations)
        self._go_home()

    def _build(self) -> physx.PhysxArticulation:
        c, scene = self.config, self.scene
        builder = scene.sim.create_articulation_builder()
        root = builder.create_link_builder()
        root.set_name("gripper_root")
        palm = builder.create_link_builder(root)
        palm.set_name("palm")
        palm.set_joint_name("lift")
        palm.set_joint_properties("prismatic", [[-1.0, 1.0]], sapien.Pose(q=_Q_DOWN), sapien.Pose(q=_Q_DOWN))
        half = np.array(c.palm_size) / 2
        palm_pose = sapien.Pose([0, 0, c.finger_length + half[2]])
        palm.add_box_collision(palm_pose, half)
        palm.add_box_visual(palm_pose, half, sapien.render.RenderMaterial(base_color=[0.3, 0.3, 0.32, 1]))
        fhalf = [c.finger_thickness / 2, c.pad_width / 2, c.finger_length / 2]
        fpose = sapien.Pose([c.finger_thickness / 2, 0, c.finger_length / 2])
        for name, yaw in (("left", 0.0), ("right", math.pi)):
            finger = builder.create_link_builder(palm)
            finger.set_name(f"finger_{name}")
            finger.set_joint_name(f"finger_{name}")
            finger.set_joint_properties("prismatic", [[0.0, c.max_opening / 2]],
                                        sapien.Pose(q=[math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]), sapien.Pose())
            finger.add_box_collision(fpose, fhalf, material=scene.finger_material)
            finger.add_box_visual(fpose, fhalf, sapien.render.RenderMaterial(base_color=[0.85, 0.85, 0.9, 1]))
        for link in builder.link_builders:
            link.collision_groups = [1, 1, 2, 0]  # shared bit in group 2 → gripper links never collide
        return builder.build(fix_root_link=True)

    # ------------------------------------------------------------------ state

    @property
    def gap(self) -> float:
        q = self.art.get_qpos()
        return float(q[1] + q[2])

    def _tcp7(self) -> np.ndarray:
        p = self.palm.entity_pose
        return np.concatenate([p.p, p.q])

    def _teleport(self, xyz, yaw: float, lift_q: float = 0.0):
        open_q = self.config.max_opening / 2
        self.art.set_root_pose(sapien.Pose(list(xyz), [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]))
        self.art.set_qpos(np.array([lift_q, open_q, open_q], np.float32))
        self.art.set_qvel(np.zeros(3, np.float32))
        self.lift_joint.set_drive_target(lift_q)
        self.lift_joint.set_drive_velocity_target(0.0)
        self._finger_velocity(self.config.close_speed)
        self.scene.touch()

    def _go_home(self):
        self._teleport(self.config.home, 0.0)

    def _finger_velocity(self, v: float):
        self.left_joint.set_drive_velocity_target(v)
        self.right_joint.set_drive_velocity_target(v)

    # ------------------------------------------------------------------ one attempt

    def approach(self, obs: Observation, u: int, v: int, angle: float) -> tuple[np.ndarray, float, float]:
        """Where to grasp: fingertip point (table xy under (u, v), grasp height), start height, top height.

        Heights come from the depth image over the strip the open fingers sweep while closing.
        """
        c, camera = self.config, self.scene.camera_record()
        tip, top = fingertip_height(height_map(camera, obs.depth), obs.mask(), u, v, angle, metres_per_pixel(camera),
                                    opening=c.max_opening, finger_thickness=c.finger_thickness,
                                    pad_width=c.pad_width, grasp_depth=c.grasp_depth,
                                    depth_fraction=c.depth_fraction, min_tip_height=c.min_tip_height)
        seen = obs.depth[v, u] if obs.mask()[v, u] else None  # centre on the surface point seen at p
        x, y, _ = pixel_to_world(camera, u, v, seen)
        return np.array([x, y, tip]), top + c.clearance, top

    def execute_grasp(self, u: int, v: int, angle: float, track=None) -> GraspOutcome:
        """One grasp at pixel (u, v), closing along image direction (cos angle, sin angle).

        Teleport above, descend, close, lift, hold, judge; then put the object back down, open,
        retract out of view and let the scene settle. Uses the scene's current (cached) render
        for the approach height.
        """
        c, scene = self.config, self.scene
        dt = scene.config.physics.timestep
        obs = scene.observe()
        point, start_z, _ = self.approach(obs, u, v, angle)
        yaw = -angle  # image v points along world −y, so image angles turn the other way
        rec = _Recorder(self, c.record_every, dt, track)
        self._teleport([point[0], point[1], start_z], yaw)
        rec.sample(force=True)
        depth = start_z - point[2]

        def outcome(success: bool, reason: str, width: float, lifted: str | None = None) -> GraspOutcome:
            return GraspOutcome(success, reason, width, point, start_z, rec.trajectory(), lifted, rec.steps)

        if not self._move_lift(0.0, depth, c.descend_speed, rec, watch_block=True):
            self._retract(rec, release=False)
            return outcome(False, self._blocked_reason(obs, u, v, angle), c.max_opening)
        before = {o.model.id: o.pose7[2] for o in scene.objects}
        width = self._close(rec)
        if width <= c.min_gap:
            self._retract(rec, release=False)
            return outcome(False, "empty", width)
        if width >= c.max_opening - 0.001:
            self._retract(rec, release=False)
            return outcome(False, "too_wide", width)
        self._move_lift(depth, depth - c.lift_height, c.lift_speed, rec)
        self._wait(c.hold_s, rec)
        raised = {o.model.id: o.pose7[2] - before[o.model.id] for o in scene.objects}
        lifted = max(raised, key=raised.get) if raised else None
        held = lifted is not None and raised[lifted] > c.raise_fraction * c.lift_height
        gap = self.gap
        success = held and c.min_gap < gap < c.max_opening
        if held:
            self._move_lift(depth - c.lift_height, depth - c.place_clearance, c.lift_speed, rec)
        self._retract(rec, release=held)
        return outcome(success, "ok" if success else "slipped", width, lifted if held else None)

    def _blocked_reason(self, obs: Observation, u: int, v: int, angle: float) -> str:
        """A finger landed on the object: 'too_wide' if the object spans the opening there, else 'blocked'."""
        across = chord(obs.mask(), u, v, angle)
        wide = across is not None and across * metres_per_pixel(self.scene.camera_record()) >= self.config.max_opening
        return "too_wide" if wide else "blocked"

    def _move_lift(self, q0: float, q1: float, speed: float, rec: "_Recorder", watch_block: bool = False) -> bool:
        """Drive the palm from q0 to q1 (positive = down); False if it was stopped by contact."""
        n = max(1, math.ceil(abs(q1 - q0) / (speed * self.scene.config.physics.timestep)))
        velocity = math.copysign(speed, q1 - q0)
        for k in range(1, n + 7):
            target = q0 + (q1 - q0) * min(k / n, 1.0)
            self.lift_joint.set_drive_target(target)
            self.lift_joint.set_drive_velocity_target(velocity if k < n else 0.0)  # no damping lag on the ramp
            self.scene.step()
            rec.sample()
            if watch_block and target - self.art.get_qpos()[0] > self.config.blocked_error:
                return False
        return True

    def _close(self, rec: "_Recorder") -> float:
        """Close until the fingers stop (blocked by the object or fully shut); returns the gap."""
        self._finger_velocity(-self.config.close_speed)
        c = self.config
        limit = int(1.5 * c.max_opening / 2 / c.close_speed / self.scene.config.physics.timestep) + 10
        history = [self.gap]
        for k in range(limit):
            self.scene.step()
            rec.sample()
            history.append(self.gap)
            if history[-1] < 1e-4 or (k >= 6 and history[-4] - history[-1] < 6e-5):
                break
        return history[-1]

    def _wait(self, seconds: float, rec: "_Recorder"):
        for _ in range(int(round(seconds / self.scene.config.physics.timestep))):
            self.scene.step()
            rec.sample()

    def _retract(self, rec: "_Recorder", release: bool):
        """Open (if holding something), leave the view, and let the objects come to rest."""
        if release:
            self._finger_velocity(self.config.close_speed)
            target = self.config.max_opening - 0.002
            for _ in range(int(0.5 / self.scene.config.physics.timestep)):
                self.scene.step()
                rec.sample()
                if self.gap >= target:
                    break
        self._go_home()
        rec.sample(force=True)
        rec.steps += self.scene.settle()


class _Recorder:
    """Samples the fingertip pose and opening (and the tracked object's pose) every few physics steps."""

    def __init__(self, gripper: Gripper, every: int, dt: float, track=None):
        self.g, self.every, self.dt, self.track = gripper, every, dt, track
        self.steps = 0
        self.t, self.pose, self.width, self.object_pose = [], [], [], []

    def sample(self, force: bool = False):
        if not force:
            self.steps += 1
            if self.steps % self.every:
                return
        self.t.append(int(round(self.steps * self.dt * 1e9)))
        self.pose.append(self.g._tcp7())
        self.width.append(self.g.gap)
        if self.track is not None:
            self.object_pose.append(self.track.pose7)

    def trajectory(self) -> Trajectory:
        return Trajectory(np.array(self.t, np.int64), np.array(self.pose).reshape(-1, 7), np.array(self.width),
                          np.array(self.object_pose).reshape(-1, 7))
