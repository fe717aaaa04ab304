"""The in-memory grasp episode (docs/DESIGN.md §3), the training sample derived from it and its provenance.

An :class:`Episode` checks itself on construction, so a bad value is caught where it is made
(the collector, a converter) and not three files later in a training loop. Its metadata maps
one-to-one onto ``schemas/grasp_episode/1.json`` via :meth:`Episode.meta` / :meth:`Episode.from_meta`;
the images travel beside it as arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mgdata import __version__
from mgdata.errors import DataError
from mgdata.episode.schema import CURRENT, validate

__all__ = ["ANGLE_STEP", "AUGMENTED_SCHEMA", "DEPTH_FIELDS", "EPISODE_SCHEMA", "IDEAL_SENSOR", "IMAGE_FIELDS",
           "NO_RANDOMIZATION", "N_ANGLES",
           "REASONS", "Camera", "Episode", "Grasp", "SceneObject", "TrainingSample", "Trajectory", "angle_of_index",
           "episodes_equal", "index_of_angle", "provenance"]

EPISODE_SCHEMA = "metagrasp.grasp_episode"
#: The record of where one augmented training sample came from (``schemas/augmented_sample/1.json``).
AUGMENTED_SCHEMA = "metagrasp.augmented_sample"
N_ANGLES = 16
ANGLE_STEP = math.pi / 8  # the paper's 16 bins k·π/8 over [0, 2π)
IMAGE_FIELDS = ("pre_rgb", "pre_mask", "post_rgb", "post_mask")
#: The optional float32 depth images of an episode (m, 0 = no reading): the pre-grasp and the post view's.
DEPTH_FIELDS = ("depth", "post_depth")
REASONS = ("ok", "blocked", "empty", "slipped", "unconfirmed", "too_wide", "collision")
#: ``scene.randomization`` of an episode rendered as its scene was configured (and of every one before v1.3).
NO_RANDOMIZATION = {"profile": "none"}
#: ``sensor`` of an episode recorded from the rendered images (and of every one before v1.4): the shape of
#: ``mgrobot.sim.sensor.SensorModel.to_dict()`` for its ``ideal`` preset.
IDEAL_SENSOR = {"name": "ideal", "depth": None, "colour": None}


def _finite(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise DataError(f"{name}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{name}: contains NaN or inf")
    return arr


@dataclass
class SceneObject:
    id: str
    set: str
    mesh_hash: str
    scale: float
    pose: np.ndarray  # x y z qw qx qy qz in the world frame
    source: str = ""  # where the mesh came from: "procedural:<family>" or its file path ("" before v1.3)

    def __post_init__(self):
        if not self.id:
            raise DataError("scene.objects.id: empty object id")
        self.pose = _finite(f"scene.objects[{self.id}].pose", self.pose, (7,))
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise DataError(f"scene.objects[{self.id}].scale: {self.scale} is not a positive number")


@dataclass
class Camera:
    K: np.ndarray
    world_T_camera: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        self.K = _finite("camera.K", self.K, (3, 3))
        self.world_T_camera = _finite("camera.world_T_camera", self.world_T_camera, (4, 4))
        if self.width < 1 or self.height < 1:
            raise DataError(f"camera: image size {self.width}x{self.height} is empty")


@dataclass
class Grasp:
    u: int
    v: int
    angle_index: int
    angle: float
    world_point: np.ndarray
    approach_height: float
    width: float
    success: bool
    reason: str

    def __post_init__(self):
        if not 0 <= int(self.angle_index) < N_ANGLES:
            raise DataError(f"grasp.angle_index: {self.angle_index} is outside 0..{N_ANGLES - 1}")
        if not (math.isfinite(self.angle) and 0 <= self.angle < 2 * math.pi):
            raise DataError(f"grasp.angle: {self.angle} is outside [0, 2π)")
        self.world_point = _finite("grasp.world_point", self.world_point, (3,))
        for name in ("approach_height", "width"):
            if not math.isfinite(getattr(self, name)):
                raise DataError(f"grasp.{name}: is NaN or inf")
        if self.reason not in REASONS:
            raise DataError(f"grasp.reason: {self.reason!r} is not one of {', '.join(REASONS)}")
        self.u, self.v, self.angle_index = int(self.u), int(self.v), int(self.angle_index)
        self.success = bool(self.success)


@dataclass
class Trajectory:
    t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    pose: np.ndarray = field(default_factory=lambda: np.zeros((0, 7), np.float64))
    width: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    object_pose: np.ndarray = field(default_factory=lambda: np.zeros((0, 7), np.float64))  # empty: not tracked

    def __post_init__(self):
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64).reshape(-1)
        n = len(self.t_ns)
        self.pose = _finite("trajectory.pose", np.asarray(self.pose, np.float64).reshape(-1, 7), (n, 7))
        self.width = _finite("trajectory.width", self.width, (n,))
        obj = np.asarray(self.object_pose, np.float64).reshape(-1, 7)
        self.object_pose = _finite("trajectory.object_pose", obj, (n if len(obj) else 0, 7))
        if n and (np.any(np.diff(self.t_ns) < 0) or self.t_ns[0] < 0):
            raise DataError("trajectory.t_ns: times must be non-negative and non-decreasing")


@dataclass
class TrainingSample:
    """Paper §III-B: success → (φ, p, C′, I′; 1), failure → (φ, p, C, I; 0)."""

    rgb: np.ndarray
    mask: np.ndarray
    u: int
    v: int
    angle: float
    label: int


@dataclass
class Episode:
    episode_id: int
    shard: str
    seed: int
    collector: str
    objects: list[SceneObject]
    camera: Camera
    grasp: Grasp
    pre_rgb: np.ndarray
    pre_mask: np.ndarray
    post_rgb: np.ndarray
    post_mask: np.ndarray
    depth: np.ndarray | None = None  # pre-grasp depth as the sensor gave it: metres, float32, 0 = no reading
    trajectory: Trajectory = field(default_factory=Trajectory)
    workspace_size: float = 0.4
    texture_id: str = "grey"
    lighting_id: str = "default"
    stamp_ns: int = 0
    #: The domain randomization values of this trial (mgrobot.sim.randomize); {"profile": "none"}: none.
    randomization: dict = field(default_factory=lambda: dict(NO_RANDOMIZATION))
    #: The camera the images came from and every parameter of it (mgrobot.sim.sensor.SensorModel.to_dict()).
    sensor: dict = field(default_factory=lambda: dict(IDEAL_SENSOR))
    #: The post view's depth as the sensor gave it (as ``depth``), the view ``post_rgb`` shows: a CGS
    #: positive's corrected pose. None where not recorded (no depth, or recorded before v1.5).
    post_depth: np.ndarray | None = None

    def __post_init__(self):
        h, w = self.camera.height, self.camera.width
        for name in IMAGE_FIELDS:
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray):
                raise DataError(f"{name}: expected a numpy array, got {type(arr).__name__}")
            want_shape = (h, w, 3) if name.endswith("rgb") else (h, w)
            want_dtype = np.uint8 if name.endswith("rgb") else np.bool_
            if arr.dtype != want_dtype:
                raise DataError(f"{name}: dtype {arr.dtype}, expected {np.dtype(want_dtype)}")
            if arr.shape != want_shape:
                raise DataError(f"{name}: shape {arr.shape}, expected {want_shape}")
        for name in DEPTH_FIELDS:
            arr = getattr(self, name)
            if arr is not None and (not isinstance(arr, np.ndarray) or arr.dtype != np.float32 or arr.shape != (h, w)):
                got = f"{arr.dtype} {arr.shape}" if isinstance(arr, np.ndarray) else type(arr).__name__
                raise DataError(f"{name}: {got}, expected float32 {(h, w)}")
        if self.post_depth is not None and self.depth is None:
            raise DataError("post_depth: recorded without the pre-grasp depth")
        if not (0 <= self.grasp.u < w and 0 <= self.grasp.v < h):
            raise DataError(f"grasp.u/v: pixel ({self.grasp.u}, {self.grasp.v}) is outside the {w}x{h} image")
        if not self.objects:
            raise DataError("scene.objects: an episode needs at least one object")
        if self.episode_id < 0 or self.seed < 0:
            raise DataError("episode_id/seed: must be non-negative")

    @property
    def label(self) -> int:
        return int(self.grasp.success)

    @property
    def trainable(self) -> bool:
        """False for a first success the confirming grasp did not repeat: neither label is true of
        its images, so (as the authors' release) it yields no training sample."""
        return self.grasp.reason != "unconfirmed"

    def sample(self) -> TrainingSample:
        if not self.trainable:
            raise DataError(f"episode {self.episode_id}: an unconfirmed grasp yields no training sample")
        rgb, mask = (self.post_rgb, self.post_mask) if self.grasp.success else (self.pre_rgb, self.pre_mask)
        g = self.grasp
        return TrainingSample(rgb, mask, g.u, g.v, g.angle, self.label)

    def sample_depth(self) -> np.ndarray | None:
        """The depth of :meth:`sample`'s view: ``post_depth`` for a success, ``depth`` for a failure; None
        without depth. A success whose post view has no depth (recorded before v1.5) is refused: its
        pre-grasp depth shows the object where the image does not."""
        if self.depth is None:
            return None
        if not self.grasp.success:
            return self.depth
        if self.post_depth is None:
            raise DataError(f"episode {self.episode_id}: a success without post_depth (recorded before episode "
                            "v1.5): its only depth is the pre-grasp view's, not its sample's")
        return self.post_depth

    def sample_pre(self) -> TrainingSample:
        """The pre-grasp view (φ, p, C, I; label), whatever the outcome: the random rule's sample."""
        g = self.grasp
        return TrainingSample(self.pre_rgb, self.pre_mask, g.u, g.v, g.angle, self.label)

    def meta(self) -> dict:
        """The schema-shaped metadata (everything but the images)."""
        g, c, t = self.grasp, self.camera, self.trajectory
        return {
            "schema": EPISODE_SCHEMA,
            "schema_version": CURRENT[EPISODE_SCHEMA],
            "software_version": __version__,
            "episode_id": int(self.episode_id),
            "shard": self.shard,
            "seed": int(self.seed),
            "collector": self.collector,
            "stamp_ns": int(self.stamp_ns),
            "scene": {
                "objects": [{"id": o.id, "set": o.set, "mesh_hash": o.mesh_hash, "scale": float(o.scale),
                             "pose": o.pose.tolist(), "source": o.source} for o in self.objects],
                "workspace_size": float(self.workspace_size),
                "texture_id": self.texture_id,
                "lighting_id": self.lighting_id,
                "randomization": self.randomization,
            },
            "camera": {"K": c.K.tolist(), "world_T_camera": c.world_T_camera.tolist(),
                       "width": int(c.width), "height": int(c.height)},
            "grasp": {"u": g.u, "v": g.v, "angle_index": g.angle_index, "angle": float(g.angle),
                      "world_point": g.world_point.tolist(), "approach_height": float(g.approach_height),
                      "width": float(g.width), "success": g.success, "reason": g.reason},
            "images": {"has_depth": self.depth is not None, "has_post_depth": self.post_depth is not None},
            "trajectory": {"t_ns": t.t_ns.tolist(), "pose": t.pose.tolist(), "width": t.width.tolist(),
                           "object_pose": t.object_pose.tolist()},
            "sensor": self.sensor,
        }

    @classmethod
    def from_meta(cls, meta: dict, images: dict[str, np.ndarray], where: str = "episode") -> "Episode":
        """Rebuild an episode from schema-valid metadata and its image arrays."""
        validate(EPISODE_SCHEMA, _structure(meta), where)
        s, c, g, t = meta["scene"], meta["camera"], meta["grasp"], meta["trajectory"]
        for name in DEPTH_FIELDS:
            if meta["images"][f"has_{name}"] != (images.get(name) is not None):
                raise DataError(f"{where}: images.has_{name} does not match the stored {name} image")
        try:
            return cls(
                episode_id=meta["episode_id"], shard=meta["shard"], seed=meta["seed"], collector=meta["collector"],
                stamp_ns=meta["stamp_ns"],
                objects=[SceneObject(o["id"], o["set"], o["mesh_hash"], o["scale"], np.array(o["pose"]), o["source"])
                         for o in s["objects"]],
                workspace_size=s["workspace_size"], texture_id=s["texture_id"], lighting_id=s["lighting_id"],
                randomization=s["randomization"], sensor=meta["sensor"],
                camera=Camera(np.array(c["K"]), np.array(c["world_T_camera"]), c["width"], c["height"]),
                grasp=Grasp(g["u"], g["v"], g["angle_index"], g["angle"], np.array(g["world_point"]),
                            g["approach_height"], g["width"], g["success"], g["reason"]),
                trajectory=Trajectory(np.array(t["t_ns"], np.int64), np.array(t["pose"], np.float64).reshape(-1, 7),
                                      np.array(t["width"], np.float64),
                                      np.array(t["object_pose"], np.float64).reshape(-1, 7)),
                **{k: images[k] for k in IMAGE_FIELDS}, **{k: images.get(k) for k in DEPTH_FIELDS},
            )
        except KeyError as e:
            raise DataError(f"{where}: image {e.args[0]} is missing") from None
        except DataError as e:
            raise DataError(f"{where}: {e}") from None


def _structure(meta: dict) -> dict:
    """``meta`` with the trajectory's long arrays cut to two rows for jsonschema.

    jsonschema walks every pose of a trajectory (≈ 10 ms for a 100-step one); their shapes and
    values are checked in bulk by :class:`Trajectory` with numpy instead, so the schema checks
    the structure on a sample and numpy the numbers.
    """
    traj = meta.get("trajectory")
    if not isinstance(traj, dict):
        return meta
    head = {k: (v[:2] if isinstance(v, list) else v) for k, v in traj.items()}
    return {**meta, "trajectory": head}


def angle_of_index(i: int) -> float:
    """Angle of bin ``i`` (radians): i·π/8."""
    return i * ANGLE_STEP


def index_of_angle(angle: float) -> int:
    """Nearest of the 16 bins to ``angle`` (radians), wrapping at 2π."""
    return int(round(angle / ANGLE_STEP)) % N_ANGLES


def episodes_equal(a: Episode, b: Episode) -> bool:
    """Metadata equal and every image bit-exact (the round-trip criterion)."""
    if a.meta() != b.meta():
        return False
    for name in IMAGE_FIELDS:
        if not np.array_equal(getattr(a, name), getattr(b, name)):
            return False
    for name in DEPTH_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if (x is None) != (y is None) or (x is not None and x.tobytes() != y.tobytes()):
            return False
    return True


def provenance(source_episode_id: int, source_shard: str, flip: bool, degrees: float) -> dict:
    """The schema-valid provenance record of one augmented sample: its source episode and variant."""
    doc = {
        "schema": AUGMENTED_SCHEMA,
        "schema_version": CURRENT[AUGMENTED_SCHEMA],
        "source_episode_id": int(source_episode_id),
        "source_shard": str(source_shard),
        "flip": bool(flip),
        "degrees": float(degrees),
    }
    validate(AUGMENTED_SCHEMA, doc, "augmented sample")
    return doc
