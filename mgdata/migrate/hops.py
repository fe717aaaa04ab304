"""Schema migrations: a registry of version hops, kept forever (docs/DESIGN.md §4).

Each hop upgrades one record type by one version step as a pure function on its JSON dict, named
``RECORD_vA_B_to_vC_D`` after the versions it joins. Files are migrated by chaining hops up to
:data:`mgdata.episode.schema.CURRENT`; LeRobot dropped old hops and stranded users with old data, so a hop
is never removed here, only added.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from mgdata.errors import VersionError
from mgdata.episode.records import IDEAL_SENSOR
from mgdata.episode.schema import CURRENT, parse_version

__all__ = ["HOPS", "Hop", "chain", "dataset_v1_0_to_v1_1", "episode_v1_0_to_v1_1", "episode_v1_1_to_v1_2",
           "episode_v1_2_to_v1_3", "episode_v1_3_to_v1_4", "episode_v1_4_to_v1_5", "hop", "upgrade"]


@dataclass(frozen=True)
class Hop:
    """One registered step: ``upgrade`` takes a ``schema`` record from ``source`` to ``target``."""

    schema: str
    source: str
    target: str
    upgrade: Callable[[dict], dict]
    why: str


HOPS: dict[tuple[str, str], Hop] = {}


def hop(schema: str, source: str, target: str, why: str):
    """Register the decorated function as the hop of ``schema`` from ``source`` to ``target``."""
    def register(fn: Callable[[dict], dict]):
        HOPS[(schema, source)] = Hop(schema, source, target, fn, why)
        return fn
    return register


@hop("metagrasp.grasp_episode", "1.0", "1.1", "scene gained texture_id and lighting_id (texture-change scenario)")
def episode_v1_0_to_v1_1(doc: dict) -> dict:
    scene = dict(doc["scene"])
    scene.setdefault("texture_id", "grey")
    scene.setdefault("lighting_id", "default")
    return {**doc, "scene": scene, "schema_version": "1.1"}


@hop("metagrasp.grasp_episode", "1.1", "1.2", "trajectory gained object_pose (3D replay of the grasped object)")
def episode_v1_1_to_v1_2(doc: dict) -> dict:
    return {**doc, "trajectory": {**doc["trajectory"], "object_pose": []}, "schema_version": "1.2"}


@hop("metagrasp.grasp_episode", "1.2", "1.3",
     "scene gained randomization (domain randomization values) and objects[].source (where each mesh came from)")
def episode_v1_2_to_v1_3(doc: dict) -> dict:
    scene = dict(doc["scene"])
    scene.setdefault("randomization", {"profile": "none"})  # every episode before 1.3 was rendered unrandomized
    scene["objects"] = [{"source": "", **o} for o in scene["objects"]]
    return {**doc, "scene": scene, "schema_version": "1.3"}


@hop("metagrasp.grasp_episode", "1.3", "1.4", "gained sensor (the camera model and its parameters)")
def episode_v1_3_to_v1_4(doc: dict) -> dict:
    # every episode before 1.4 was recorded from the rendered images
    return {**doc, "sensor": doc.get("sensor", dict(IDEAL_SENSOR)), "schema_version": "1.4"}


@hop("metagrasp.grasp_episode", "1.4", "1.5",
     "images gained has_post_depth (the depth of the post view, the one a positive's sample shows)")
def episode_v1_4_to_v1_5(doc: dict) -> dict:
    # before 1.5 only the pre-grasp depth was recorded: the post view's cannot be recovered
    images = {**doc["images"], "has_post_depth": doc["images"].get("has_post_depth", False)}
    return {**doc, "images": images, "schema_version": "1.5"}


@hop("metagrasp.dataset", "1.0", "1.1", "root gained next_episode_id (resume) and episode_schema_version")
def dataset_v1_0_to_v1_1(doc: dict) -> dict:
    # next_episode_id needs the episode_id array; the Zarr migrator fills it in after this hop.
    return {**doc, "next_episode_id": doc.get("next_episode_id", 0),
            "episode_schema_version": CURRENT["metagrasp.grasp_episode"], "schema_version": "1.1"}


def chain(schema: str, version: str) -> list[Hop]:
    """The hops from ``version`` to the current version; refuses a newer or unknown one."""
    current = CURRENT[schema]
    if parse_version(version) > parse_version(current):
        raise VersionError(f"{schema} v{version} is newer than this metagrasp (v{current}); upgrade metagrasp")
    hops, v = [], version
    while v != current:
        h = HOPS.get((schema, v))
        if h is None:
            raise VersionError(f"{schema} v{v}: no migration to v{current} is known")
        hops.append(h)
        v = h.target
    return hops


def upgrade(doc: dict) -> dict:
    """``doc`` brought to the current version of its schema (unchanged when already current)."""
    for h in chain(doc.get("schema", "?") if doc.get("schema") in CURRENT else _unknown(doc),
                   str(doc.get("schema_version", "?"))):
        doc = h.upgrade(doc)
    return doc


def _unknown(doc: dict) -> str:
    raise VersionError(f"unknown record type {doc.get('schema')!r}; expected one of {', '.join(CURRENT)}")
