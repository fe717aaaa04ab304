"""Where objects lie: one placed on the table, several placed apart or dropped in a pile, and in view.

Shared by collection, the evaluation scenarios (isolated objects, clutter) and the pile
collector, so the clutter a network is trained on is built exactly like the clutter it is tested
on, and one test (:func:`on_table`) says whether an object is still on the table.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from mgdata.errors import DataError

from mgrobot.sim.constants import RESTS

if TYPE_CHECKING:
    from mgrobot.sim.objects import ObjectModel
    from mgrobot.sim.bodies import PlacedObject
    from mgrobot.sim.scene import GraspScene, Observation

__all__ = ["APART_GAP", "MIN_VISIBLE", "PILE_BOX_HALF", "Unplaceable", "base_id", "clear", "drop_pile", "instances",
           "keep_in_view", "lost_why", "min_visible", "on_table", "place_apart", "place_object", "remove_lost"]

PILE_BOX_HALF = 0.11  # m: pile objects are dropped into a 22 cm box, taken away before the first grasp
APART_GAP = 0.03  # m kept free between isolated objects (room for a finger), relaxed if they do not fit
MIN_VISIBLE = 20  # pixels at 224²; fewer means the object fell out of view (see min_visible)


def min_visible(scene: GraspScene) -> int:
    """:data:`MIN_VISIBLE` at this scene's image size: the same area of table, never under 4 pixels
    (at 64² a small prism standing upright shows 17 pixels and was taken for lost)."""
    return max(4, round(MIN_VISIBLE * (scene.config.image_size / 224) ** 2))


class Unplaceable(DataError):
    """An object that never came to rest in view, however it was placed (:func:`keep_in_view`):
    the trial is not made, and the run goes on. ``object_id``: the object's id ("pile" for a pile)."""

    def __init__(self, message: str, object_id: str):
        super().__init__(message)
        self.object_id = object_id


def on_table(scene: GraspScene, obj: PlacedObject) -> bool:
    """The centre of the object's bounding box is over the workspace and not fallen under the table top.

    The centre, not the body's frame: a mesh file's origin lies wherever the file puts it, often
    beside or under a scanned object, and a flat object lying upside down then has its origin
    under the table (a test of the origin is exact for centred models only).
    """
    p = obj.entity.pose
    lo, hi = obj.model.vertices.min(0), obj.model.vertices.max(0)
    x, y, z = Rotation.from_quat(np.roll(p.q, -1)).apply((lo + hi) / 2) + p.p
    h = scene.config.workspace / 2
    return abs(x) < h and abs(y) < h and z > -0.01


def place_object(scene: GraspScene, obj: PlacedObject, rng: np.random.Generator,
                 xy: tuple[float, float] | None = None, yaw: float | None = None, settle: bool = True, quat=None,
                 drop_s: float = 0.75, drop_damping: tuple[float, float] = (2.0, 20.0)) -> PlacedObject:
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
    import sapien

    if scene.config.rest not in RESTS:
        raise DataError(f"rest {scene.config.rest!r}: choose one of {', '.join(RESTS)}")
    model = obj.model
    drop = scene.config.rest == "random" and yaw is None and quat is None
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
        room = scene.config.workspace / 2 - scene.config.place_margin - (hi - lo)[:2] / 2
        room = np.maximum(room, 0.0)
        xy = rng.uniform(-room, room)
    pos = np.array([xy[0] - centre[0], xy[1] - centre[1], lift - lo[2]])
    obj.body.kinematic = False
    obj.entity.set_pose(sapien.Pose(pos, np.roll(rot.as_quat(), 1)))
    obj.body.set_linear_velocity([0, 0, 0])
    obj.body.set_angular_velocity([0, 0, 0])
    scene.touch()
    if not settle:
        return obj
    if not drop:
        scene.settle()
        return obj
    scene.stats.drops += 1
    damping = obj.body.linear_damping, obj.body.angular_damping
    obj.body.set_linear_damping(drop_damping[0])
    obj.body.set_angular_damping(drop_damping[1])
    # 8 still steps in a row: a body tipping over an edge passes the speed test for a step or two
    rested = scene.settle(drop_s, hold=8) < int(drop_s / scene.config.physics.timestep)
    obj.body.set_linear_damping(damping[0])
    obj.body.set_angular_damping(damping[1])
    if rested:
        world = _world_vertices(obj)
        if np.abs(world[:, :2]).max() <= scene.config.workspace / 2 and world[:, 2].min() > -0.01:
            return obj
    scene.stats.rest_fallbacks += 1
    return place_object(scene, obj, rng, xy=given_xy, quat=model.rest_quat)


def _world_vertices(obj: PlacedObject) -> np.ndarray:
    """The object's mesh vertices where its body now is (world frame)."""
    p = obj.entity.pose
    return Rotation.from_quat(np.roll(p.q, -1)).apply(obj.model.vertices) + p.p


def _lowest(obj: PlacedObject) -> float:
    return float(_world_vertices(obj)[:, 2].min())


def lost_why(scene: GraspScene, obj: PlacedObject, visible: int | None = None) -> str | None:
    """Why ``obj`` is out of play (parked, off the table, or fewer than ``visible`` pixels, default
    :func:`min_visible`), in words for an error; None while it lies in view."""
    if obj.body.kinematic:
        return "it is not on the table"
    if not on_table(scene, obj):
        return "it came to rest off the table"
    visible = min_visible(scene) if visible is None else visible
    shown = int(scene.observe().mask(obj).sum())
    if shown >= visible:
        return None
    if _lowest(obj) < -0.002:
        return f"it sank into the table ({-1000 * _lowest(obj):.0f} mm under the top) and shows {shown} pixels"
    return (f"it shows {shown} pixels at {scene.config.image_size}², fewer than the {visible} that count as in view "
            "(too small to see at this image size?)")


def remove_lost(scene: GraspScene, visible: int | None = None) -> int:
    """Remove the objects in play that left the workspace or the view (fewer than ``visible`` pixels,
    default :func:`min_visible`); returns how many."""
    lost = [o for o in scene.in_play() if lost_why(scene, o, visible) is not None]
    for obj in lost:
        scene.remove_object(obj)
    return len(lost)


def keep_in_view(scene: GraspScene, obj: PlacedObject, rng: np.random.Generator,
                 tries: int = 4) -> tuple[Observation, int]:
    """(the current observation with ``obj`` in view, how many times it had to be re-placed).

    An object that left the workspace or the view is placed afresh: up to ``tries`` times as the
    scene's rest says (rest "random": fresh random orientations), then once broadest side down;
    one still out of view then raises :class:`Unplaceable`, whose message says why.
    """
    why = lost_why(scene, obj)
    placed = 0
    while why is not None:
        if placed == tries + 1:
            raise Unplaceable(f"{obj.model.id}: not in view after {placed} placements: {why}{_too_large(scene, obj)}",
                              obj.model.id)
        placed += 1
        place_object(scene, obj, rng, quat=obj.model.rest_quat if placed > tries else None)
        why = lost_why(scene, obj)
    return scene.observe(), placed


def _too_large(scene: GraspScene, obj: PlacedObject) -> str:
    """The hint for an object whose broadest side does not fit the workspace less its margins."""
    room = scene.config.workspace - 2 * scene.config.place_margin
    foot = obj.model.extents[:2]
    if foot.max() <= room:
        return ""
    return (f" (it is larger than the workspace: {100 * foot[0]:.0f} × {100 * foot[1]:.0f} cm on its broadest side, "
            f"{100 * room:.0f} cm of room)")


def clear(scene: GraspScene) -> None:
    """Take every object out of the scene."""
    for obj in list(scene.objects):
        scene.remove_object(obj)


def instances(models: list[ObjectModel], n: int, rng: np.random.Generator) -> list[ObjectModel]:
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
    """Vertices turned by ``rot`` and their bounding-box centre (:func:`place_object` centres the box on xy)."""
    pts = rot.apply(model.vertices)
    return pts, (pts.min(0) + pts.max(0)) / 2


def place_apart(scene: GraspScene, models: list[ObjectModel], rng: np.random.Generator, res: float = 0.002):
    """Place the models (largest first) at random poses whose footprints stay ``APART_GAP`` apart.

    Footprints are the convex hulls of the rotated meshes, rasterised at ``res``; the gap shrinks
    towards 0 while a model does not fit, and a model that never fits is placed anyway.

    With the scene's rest "random", each model is first dropped alone at a random orientation and
    left to settle (:func:`place_object`, its fallback included), and the orientation it
    came to rest in replaces the broadest-side-down one: footprints are then those of poses already
    at rest, which stay at rest when moved and turned about the vertical, so the objects are still
    apart after the final settle (a footprint guessed from the drop orientation would not be).
    """
    cfg = scene.config
    half = cfg.workspace / 2 - cfg.place_margin
    cells = int(round(cfg.workspace / res))
    occupied = np.zeros((cells, cells), np.uint8)
    order = sorted(models, key=lambda m: -float(np.prod(m.extents[:2])))
    rests = {m.id: m.rest_quat for m in order}
    if cfg.rest == "random":
        for model in order:
            obj = scene.add_object(model)
            place_object(scene, obj, rng)
            rests[model.id] = tuple(obj.pose7[3:])
            scene.remove_object(obj)
    tries = 200
    for model in order:
        obj = scene.add_object(model)
        rest = Rotation.from_quat(np.roll(rests[model.id], -1))
        for k in range(tries):
            yaw = float(rng.uniform(-math.pi, math.pi))
            pts, centre = _rotated(model, Rotation.from_euler("z", yaw) * rest)
            foot = pts[:, :2] - centre[:2]
            room = np.maximum(half - (foot.max(0) - foot.min(0)) / 2, 0.0)
            xy = rng.uniform(-room, room)
            hull = cv2.convexHull(np.round((foot + xy + cfg.workspace / 2) / res).astype(np.int32))
            shape = np.zeros_like(occupied)
            cv2.fillConvexPoly(shape, hull, 1)
            gap_px = int(round(APART_GAP * (1 - k / tries) / res))
            grown = cv2.dilate(shape, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * gap_px + 1,) * 2))
            if not (grown & occupied).any():
                break
        occupied |= shape
        place_object(scene, obj, rng, xy=tuple(xy), yaw=yaw, quat=rests[model.id], settle=False)
    scene.settle()


def drop_pile(scene: GraspScene, models: list[ObjectModel], rng: np.random.Generator):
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
        room = np.maximum(PILE_BOX_HALF - 0.002 - (pts.max(0) - pts.min(0))[:2] / 2, 0.0)  # inside the walls
        xy = rng.uniform(-room, room)
        top = max([float(_world_vertices(o)[:, 2].max()) for o in scene.in_play()] + [0.0])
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
    """Four static walls around a square of side 2·PILE_BOX_HALF at the workspace centre."""
    import sapien

    builder = scene.sim.create_actor_builder()
    h = PILE_BOX_HALF + wall / 2
    for x, y, sx, sy in ((h, 0, wall, 2 * h), (-h, 0, wall, 2 * h), (0, h, 2 * h, wall), (0, -h, 2 * h, wall)):
        builder.add_box_collision(sapien.Pose([x, y, height / 2]), [sx / 2 + wall / 2, sy / 2 + wall / 2, height / 2],
                                  material=scene.object_material)
    return builder.build_static("pile_box")
