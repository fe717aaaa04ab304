"""What a collection is: :class:`CollectConfig`, and the run record ``collect.json`` in its folder.

A run lives in one folder ``DIR``: ``collect.json`` (the configuration and one line per session)
beside the shards and MCAP parts of :mod:`mgdata.recording`. Every engine that runs workers
(the local pool, Ray tasks) prepares the folder with :func:`prepare_run` and records each
finished session with :func:`write_record`.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from mgdata import __version__
from mgdata.atomic import write_json
from mgdata.dataset import COLLECTION_SCHEMA, MANIFEST, check_manifest
from mgdata.errors import DataError
from mgdata.lock import LOCK_FILE, refuse_if_held
from mgdata.recording import shard_name
from mgdata.schema import CURRENT
from mgdata.zarr import DEFAULT_BLOCK

from mgmodel.choices import TTA

from mgrobot.collect.repair import logged_episodes
from mgrobot.errors import FieldError
from mgrobot.policy import RULES, policy_names, policy_options
from mgrobot.sim.randomize import parse_randomize
from mgrobot.sim.constants import COLLECTORS, COLLISIONS, PROFILES, RESTS, UNITS
from mgrobot.sim.sensor import SENSORS

__all__ = ["COLLECT_FILE", "MAX_PILE", "CollectConfig", "check_run", "pin_checkpoint",
           "prepare_run", "shard_name", "stored_config", "write_record"]

COLLECT_FILE = MANIFEST  # the collection manifest every reader expands a folder by
MAX_PILE = 20


@dataclass(frozen=True)
class CollectConfig:
    """Everything that decides what a collection contains (``out`` only says where it goes)."""

    objects: str = "train"  # an embedded set name or a folder of meshes
    samples: int = 6370
    workers: int = 1
    collector: str = "cgs"
    seed: int = 0
    confirm: bool = True  # re-run a CGS success on the corrected pose; keep it only if it holds
    image_size: int = 224
    profile: str = "default"  # "fast": fewer solver iterations and quicker motions (docs/DESIGN.md §5)
    continuous_angle: bool = False
    block: int = DEFAULT_BLOCK
    pile: int = 0  # 0: one object per trial (the paper); N ≥ 2: a fresh pile of 2..N objects per trial
    units: str = "auto"  # length unit of a mesh folder's files (mgrobot.sim.objects.load_mesh)
    collision: str = "auto"  # how a mesh folder's objects collide (mgrobot.sim.collision)
    rest: str = "random"  # dropped from a random orientation and settled, or "broadest" side down
    randomize: str = "standard"  # domain randomization profile (mgrobot.sim.randomize); "none": the paper's grey
    policy: str = "random"  # who picks each grasp: a random mask pixel and bin (the paper), or any registered
    # policy (on-policy: mgrobot.policy.policy_names)
    checkpoint: str = ""  # the network policy's checkpoint (a resolved path)
    checkpoint_sha256: str = ""  # ... and its content: a resume refuses the same path holding another network
    tta: str = "none"  # the network policy's test-time augmentation (mgmodel.choices.TTA), as evaluate's --tta
    rule: str = "argmax"  # ... and its decision rule over the 16 maps (mgrobot.policy.RULES)
    sensor: str = "realistic"  # the camera the recorded images come from (mgrobot.sim.sensor.SENSORS)
    out: str = ""

    def __post_init__(self):
        takes = set(policy_options(self.policy)) if self.policy in policy_names() else set()
        checks = [
            (bool(self.objects), "objects", "give a set name or a mesh folder"),
            (self.samples >= 1, "samples", f"{self.samples} must be at least 1"),
            (self.workers >= 1, "workers", f"{self.workers} must be at least 1"),
            (self.workers <= self.samples, "workers", f"{self.workers} is more than samples ({self.samples})"),
            (self.collector in COLLECTORS, "collector", f"{self.collector!r} is not one of {', '.join(COLLECTORS)}"),
            (self.seed >= 0, "seed", f"{self.seed} must be non-negative"),
            (16 <= self.image_size <= 1024, "image_size", f"{self.image_size} is outside 16..1024"),
            (self.profile in PROFILES, "profile", f"{self.profile!r} is not one of {', '.join(PROFILES)}"),
            (self.block >= 1, "block", f"{self.block} must be at least 1"),
            (self.pile == 0 or 2 <= self.pile <= MAX_PILE, "pile",
             f"{self.pile} must be 0 (one object) or 2..{MAX_PILE}"),
            (self.units in UNITS, "units", f"{self.units!r} is not one of {', '.join(UNITS)}"),
            (self.collision in COLLISIONS, "collision", f"{self.collision!r} is not one of {', '.join(COLLISIONS)}"),
            (self.rest in RESTS, "rest", f"{self.rest!r} is not one of {', '.join(RESTS)}"),
            (self.policy in policy_names(), "policy", f"{self.policy!r} is not one of {', '.join(policy_names())}"),
            ("checkpoint" not in takes or bool(self.checkpoint), "checkpoint",
             f"the {self.policy} policy needs one (a path, or pretrained)"),
            ("checkpoint" in takes or not self.checkpoint, "checkpoint", _only_with("checkpoint")),
            ("checkpoint" in takes or not self.checkpoint_sha256, "checkpoint_sha256", _only_with("checkpoint")),
            (self.tta in TTA, "tta", f"{self.tta!r} is not one of {', '.join(TTA)}"),
            (self.rule in RULES, "rule", f"{self.rule!r} is not one of {', '.join(RULES)}"),
            ("tta" in takes or self.tta == "none", "tta", _only_with("tta")),
            ("rule" in takes or self.rule == "argmax", "rule", _only_with("rule")),
            (self.sensor in SENSORS, "sensor", f"{self.sensor!r} is not one of {', '.join(SENSORS)}"),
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
        # collected before --collision and --rest: meshes collided as hulls, objects lay broadest side down
        # and before --randomize: rendered unrandomized; before --sensor: recorded the rendered images
        return cls(**{"collision": "hull", "rest": "broadest", "randomize": "none", "sensor": "ideal", **data})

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


def _read_record(out_dir: str | os.PathLike) -> dict | None:
    """collect.json, checked; where it does not pass and another run holds the folder, that run's lock
    refusal instead (it names the writer, which the record's error would not)."""
    path = Path(out_dir) / COLLECT_FILE
    if not path.is_file():
        return None
    try:
        try:
            doc = json.loads(path.read_text())
        except ValueError as e:
            raise DataError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
        return check_manifest(_mended(doc, out_dir), str(path))
    except DataError:
        refuse_if_held(out_dir)
        raise


def _mended(doc, out_dir) -> object:
    """``doc`` with the unfinished session line an earlier metagrasp wrote without ``episodes`` (the repair
    line of a resume that was killed) given the logs' count, so such a folder resumes and validates again."""
    sessions = doc.get("sessions") if isinstance(doc, dict) else None
    if isinstance(sessions, list):
        for line in sessions:
            if isinstance(line, dict) and line.get("finished") is False and "episodes" not in line:
                line["episodes"] = logged_episodes(out_dir)
    return doc


def stored_config(out_dir: str | os.PathLike) -> CollectConfig | None:
    """The configuration recorded in ``out_dir``/collect.json, or None where there is none."""
    doc = _read_record(out_dir)
    if doc is None:
        return None
    try:
        return CollectConfig.from_dict({**doc["config"], "out": str(out_dir)})
    except (ValueError, KeyError, TypeError) as e:  # a bad value in the file is no flag of this command
        raise DataError(f"{Path(out_dir) / COLLECT_FILE}: unreadable ({type(e).__name__}: {e})") from None


def write_record(config: CollectConfig, sessions: list[dict]) -> None:
    """``config.out``/collect.json, replaced atomically so a kill never leaves half of it."""
    doc = {"schema": COLLECTION_SCHEMA, "schema_version": CURRENT[COLLECTION_SCHEMA], "software_version": __version__,
           "config": config.settings(), "sessions": sessions}
    write_json(Path(config.out) / COLLECT_FILE, doc, indent=2)


def check_run(config: CollectConfig, resume: bool) -> list[dict]:
    """Whether ``config.out`` takes this run, touching nothing; returns the earlier sessions.

    ``resume`` continues a collection in a non-empty folder whose collect.json holds the same
    configuration; without it such a folder is refused (its lock file alone does not count).
    """
    if not config.out:
        raise FieldError("out", "give the folder to collect into")
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: exists and is not a folder; choose another --out")
    busy = out.is_dir() and any(p.name != LOCK_FILE for p in out.iterdir())
    if busy and not resume:
        raise DataError(f"{out}: not empty; pass --resume to continue the collection there, or choose a new --out")
    if not busy:
        return []
    stored = stored_config(out)
    if stored is None:
        raise DataError(f"{out}: not empty and holds no {COLLECT_FILE}, so it is no collection to resume; "
                        "choose a new --out")
    changed = stored.differences(config)
    if changed:
        raise DataError(f"{out} was collected with {', '.join(changed)}; --resume cannot change that "
                        "(drop those flags, or collect into a new --out)")
    return _read_record(out).get("sessions", [])


def _only_with(option: str) -> str:
    """The problem of an option given to a policy that does not take it: which policies do."""
    return f"only with --policy {' or '.join(n for n in policy_names() if option in policy_options(n))}"


def pin_checkpoint(config: CollectConfig, resume: bool) -> CollectConfig:
    """``config`` with the content hash of its network checkpoint as the file holds it now, whatever hash
    it carried: so a resume (:func:`check_run`) refuses the same path holding another network. A
    collection recorded before the hash was kept resumes without one."""
    if not config.checkpoint:
        return config
    stored = stored_config(config.out) if resume and config.out else None
    if stored is not None and stored.checkpoint and not stored.checkpoint_sha256:
        return replace(config, checkpoint_sha256="")
    try:
        with open(config.checkpoint, "rb") as f:
            digest = hashlib.file_digest(f, "sha256").hexdigest()
    except OSError as e:
        raise DataError(f"checkpoint {config.checkpoint}: unreadable ({e.strerror or e})") from None
    return replace(config, checkpoint_sha256=digest)


def prepare_run(config: CollectConfig, resume: bool) -> list[dict]:
    """:func:`check_run`, then record the config in ``config.out``; returns the earlier sessions.

    The caller holds the folder's lock (:class:`mgdata.lock.FolderLock`), so what was checked
    still holds when the workers start.
    """
    sessions = check_run(config, resume)
    Path(config.out).mkdir(parents=True, exist_ok=True)
    write_record(config, sessions)
    return sessions
