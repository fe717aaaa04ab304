"""The options of mgrobot's verbs, declared once (:func:`mgdata.options.option`): what a collection
is (:class:`CollectConfig`, which ``collect``'s flags and ``collect.json`` both come from), and the
help of options that several verbs share, without their defaults (each verb adds its own).

Light on purpose: ``metagrasp --help`` builds every parser from these, so nothing here imports
SAPIEN, torch or the collection engine.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from mgdata.errors import DataError
from mgdata.options import IMAGE_SIZE, IMAGE_SIZES, check, option, problems

from mgmodel.choices import TTA

from mgrobot.errors import FieldError
from mgrobot.policy import RULES, policy_names, policy_options
from mgrobot.sim.constants import (AUTO_METRES_MAX, AUTO_MM_MIN, COLLECTORS, COLLISIONS, PROCEDURAL, PROCEDURAL_SIZE,
                                   PROFILES, RESTS, SET_NAMES, UNITS, WORKERS_PER_CPU)
from mgrobot.sim.randomize import parse_randomize
from mgrobot.sim.sensor import SENSORS

__all__ = ["ADDRESS_HELP", "BLOCK", "COLLISION_HELP", "MAX_PILE", "OBJECTS_HELP", "PROCEDURAL_HELP", "RANDOMIZE_HELP",
           "RECORDED_BEFORE", "REST_HELP", "UNITS_HELP", "CollectConfig", "ObjectsOptions"]

MAX_PILE = 20
#: mgdata.zarr.DEFAULT_BLOCK, not imported: zarr would add 0.3-0.7 s to every ``--help`` (a test
#: checks that the two agree).
BLOCK = 64
#: What a collect.json written before a field existed was collected with: before --collision and --rest,
#: meshes collided as hulls and objects lay broadest side down; before --randomize, rendered
#: unrandomized; before --sensor, the rendered images were recorded.
RECORDED_BEFORE = {"collision": "hull", "rest": "broadest", "randomize": "none", "sensor": "ideal"}

#: What ``--randomize`` says (mgrobot.sim.randomize).
RANDOMIZE_HELP = ("domain randomization, drawn per trial and recorded in each episode's scene.randomization: none "
                  "(the paper's plain grey workspace and fixed light), or standard (procedural table textures and "
                  "tints — never an evaluation texture —, object colours, light direction/intensity/colour, camera "
                  "height ±1.5 cm and tilt ≤ 1°, pixel noise sigma ≤ 4); knobs as NAME,knob=value,... with ranges "
                  "lo:hi, e.g. standard,noise_sigma=0:8,camera_tilt_deg=0")
#: What ``--objects`` says of the generated set (mgrobot.sim.procedural).
PROCEDURAL_HELP = (f"{PROCEDURAL}[:N[:SEED]] (generated: N objects, default {PROCEDURAL_SIZE}, seed 0 — mugs, pans, "
                   "tools, rings, hooks, flat and soft-looking shapes, random unions of convex parts, a few too wide "
                   "or flat to grasp; `metagrasp objects procedural --sheet FILE.png` shows them)")
#: What ``--objects`` says: the embedded sets, the generated one, or mesh folders.
OBJECTS_HELP = f"embedded object set ({', '.join(SET_NAMES)}), {PROCEDURAL_HELP}, or a folder of .obj/.stl/.glb meshes"
#: What ``--units`` says in every verb that reads mesh folders.
UNITS_HELP = (f"length unit of mesh files: m, mm, or auto: at most {AUTO_METRES_MAX:g} unit across is "
              f"metres, more than {AUTO_MM_MIN:g} millimetres (with a warning), in between refused as ambiguous")
#: What ``--collision`` says in every verb that reads mesh folders.
COLLISION_HELP = ("how a mesh file's object collides: auto: the file's convex pieces where it holds several "
                  "(an OBJ with several o/g groups, as V-HACD writes), else coacd; coacd: CoACD convex decomposition "
                  "(seconds per mesh, cached on disk under $METAGRASP_CACHE or ~/.cache/metagrasp); parts: the "
                  "file's pieces; hull: one convex hull (fast, but it fills concavities: a fork's gap, a mug's "
                  "inside). The embedded sets keep their exact convex parts")
#: What ``--rest`` says in collect and evaluate.
REST_HELP = ("how each object comes to lie on the table: random (the paper's \"random pose\"): dropped "
             "from a uniformly random 3-D orientation and left to settle (≤ 0.75 s simulated), re-placed broadest "
             "side down where it keeps rolling or leaves the workspace; broadest: broadest side down with a random "
             "yaw. Clutter piles are dropped in random orientations either way")
#: What ``--address`` says in collect and evaluate.
ADDRESS_HELP = ("--engine ray: the Ray cluster to run on (auto: the one this machine belongs to); default: start a "
                "Ray runtime on this machine, bound to 127.0.0.1, for the run")


@dataclass(frozen=True)
class CollectConfig:
    """Everything that decides what a collection contains (``out`` only says where it goes). Each
    field declares its ``collect`` flag (:func:`mgdata.options.option`)."""

    objects: str = option("train", metavar="SET|DIR", help=OBJECTS_HELP)
    samples: int = option(6370, metavar="N", low=1, default_text="6370, the paper's",
                          help="episodes to collect; refused when the estimated size "
                               "(≈ 710 kB per episode at 224² behind the realistic sensor; with --sensor ideal "
                               "560 kB randomized, 40 kB grey) exceeds the free disk space")
    workers: int = option(1, metavar="N", low=1,
                          help=f"worker processes; at most {WORKERS_PER_CPU} per CPU and as many as the available "
                               "memory holds at ≈ 375 MB each (224²): more is refused, naming the bound")
    collector: str = option("cgs", choices=COLLECTORS,
                            help="cgs: corrective grasp strategy; random: the No-CGS ablation")
    seed: int = option(0, metavar="S", low=0, help="seed of the whole run")
    confirm: bool = option(True, flag="--no-confirm", action="store_false",
                           help="keep a CGS success without re-running it on the corrected pose")
    image_size: int = option(IMAGE_SIZE, metavar="PX", low=IMAGE_SIZES[0], high=IMAGE_SIZES[1], units="px",
                             help="square image side")
    profile: str = option("default", choices=PROFILES,
                          help="physics and motion profile; fast ≈ 30 % less physics per trial (docs/DESIGN.md §5)")
    continuous_angle: bool = option(False, action="store_true",
                                    help="draw the grasp angle uniformly instead of from the 16 bins")
    block: int = option(BLOCK, metavar="N", low=1, help="samples per Zarr shard file and commit")
    pile: int = option(0, metavar="N", low=2, high=MAX_PILE, off=0,
                       help="drop a fresh pile of 2..N objects for every trial and grasp a random pixel of any of "
                            "them (clutter data; 0: one object per trial, as in the paper)")
    units: str = option("auto", choices=UNITS, help=UNITS_HELP)
    collision: str = option("auto", choices=COLLISIONS, help=COLLISION_HELP)
    rest: str = option("random", choices=RESTS, help=REST_HELP)
    randomize: str = option("standard", metavar="PROFILE", help=RANDOMIZE_HELP)
    policy: str = option("random", choices=policy_names,
                         help="who picks each trial's grasp: random (a random object pixel and angle bin, the "
                              "paper's), or any other policy, e.g. network: the --checkpoint network's best grasp, "
                              "labelled by the same --collector rule (on-policy data: the grasps it would make, and "
                              "gets wrong)")
    checkpoint: str = option("", metavar="PATH",
                             help="with --policy network: its checkpoint ('pretrained': the shipped network); "
                                  "recorded as the resolved path")
    checkpoint_sha256: str = ""  # ... and its content: a resume refuses the same path holding another network
    tta: str = option("none", choices=TTA,
                      help="with --policy network: its test-time augmentation, as in evaluate")
    rule: str = option("argmax", choices=RULES,
                       help="with --policy network: its decision rule over the 16 maps, as in evaluate (ranked: the "
                            "grasps the headline evaluation makes)")
    sensor: str = option("realistic", choices=SENSORS,
                         help="the camera the recorded images come from: realistic (a structured-light RGB-D "
                              "camera's noisy colour, and its noisy, holed depth recorded beside it; "
                              "mgrobot.sim.sensor) or ideal (the rendered images, no depth). Labels and the stored "
                              "masks stay the simulator's; every episode records the sensor's parameters")
    out: str = ""

    def __post_init__(self):
        for name, problem in problems(self):  # bounds and choices, as declared above
            raise FieldError(name, problem)
        takes = set(policy_options(self.policy))
        checks = [
            (bool(self.objects), "objects", "give a set name or a mesh folder"),
            (self.workers <= self.samples, "workers", f"{self.workers} is more than samples ({self.samples})"),
            ("checkpoint" not in takes or bool(self.checkpoint), "checkpoint",
             f"the {self.policy} policy needs one (a path, or pretrained)"),
            ("checkpoint" in takes or not self.checkpoint, "checkpoint", _only_with("checkpoint")),
            ("checkpoint" in takes or not self.checkpoint_sha256, "checkpoint_sha256", _only_with("checkpoint")),
            ("tta" in takes or self.tta == "none", "tta", _only_with("tta")),
            ("rule" in takes or self.rule == "argmax", "rule", _only_with("rule")),
        ]
        for ok, name, problem in checks:
            if not ok:
                raise FieldError(name, problem)
        parse_randomize(self.randomize)  # a bad profile or knob is a FieldError naming "randomize"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "CollectConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise DataError(f"collect config: unknown keys {', '.join(unknown)} (written by a newer metagrasp?)")
        return cls(**{**RECORDED_BEFORE, **data})

    def settings(self) -> dict:
        """The fields that decide the contents: all but ``out`` (a collection may move)."""
        return {k: v for k, v in self.to_dict().items() if k != "out"}

    def worker_ids(self, worker: int) -> range:
        """Worker ``worker``'s contiguous share of the global ids 0..samples-1 (the first ones get the remainder)."""
        base, extra = divmod(self.samples, self.workers)
        start = worker * base + min(worker, extra)
        return range(start, start + base + (worker < extra))

    def differences(self, other: "CollectConfig") -> list[str]:
        """``name=value`` of this config for every field (but ``out``) where ``other`` differs."""
        return [f"{f.name}={getattr(self, f.name)!r}" for f in fields(self)
                if f.name != "out" and getattr(self, f.name) != getattr(other, f.name)]


def _only_with(option: str) -> str:
    """The problem of an option given to a policy that does not take it: which policies do."""
    return f"only with --policy {' or '.join(n for n in policy_names() if option in policy_options(n))}"


@dataclass(frozen=True)
class ObjectsOptions:
    """How ``objects`` reads a set and how many of its objects it lists (the set and ``--sheet`` are its
    arguments)."""

    limit: int | None = option(metavar="N", low=1, help="only the first N objects (listed and drawn)")
    units: str = option("auto", choices=UNITS, help=UNITS_HELP)
    collision: str = option("auto", choices=COLLISIONS, help=COLLISION_HELP)

    def __post_init__(self):
        check(self)
