"""What a grasp scene is built from: its PhysX settings and its workspace, camera and looks (docs/DESIGN.md §5).

Plain dataclasses, no SAPIEN, so the modules that build parts of a scene share them without
importing the scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["PhysicsConfig", "SceneConfig"]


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
    rest: str = "broadest"  # layouts.place_object: "broadest" side down, or "random" (dropped from any 3-D orientation)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
