"""Load the JSON Schema files in ``schemas/`` and check records and versions against them.

The schema files are the single statement of each record's shape; this module never restates
them. Versions are ``MAJOR.MINOR``: a newer major is refused, an older minor names the migrate
command, and :mod:`mgdata.migrate` holds the hops.
"""

from __future__ import annotations

import functools
import json
from importlib import resources

import jsonschema

from mgdata.errors import DataError, VersionError

__all__ = ["CURRENT", "check_version", "load", "parse_version", "validate"]

#: The version this code writes, per record type.
CURRENT = {
    "metagrasp.grasp_episode": "1.5",
    "metagrasp.dataset": "1.1",
    "metagrasp.augmented_sample": "1.0",
    "metagrasp.collection": "1.0",
}


def parse_version(text: str) -> tuple[int, int]:
    try:
        major, minor = str(text).split(".")
        return int(major), int(minor)
    except ValueError:
        raise DataError(f"bad schema version {text!r}: expected MAJOR.MINOR") from None


@functools.lru_cache(maxsize=None)
def load(name: str, major: int) -> dict:
    """The schema document of record type ``name`` (e.g. ``metagrasp.grasp_episode``) at ``major``."""
    folder = name.split(".", 1)[-1]
    try:
        text = resources.files("metagrasp_schemas").joinpath(folder, f"{major}.json").read_text()
    except FileNotFoundError:
        raise VersionError(f"no schema {name} v{major} in this metagrasp; upgrade metagrasp") from None
    return json.loads(text)


@functools.lru_cache(maxsize=None)
def _validator(name: str, major: int) -> jsonschema.protocols.Validator:
    doc = load(name, major)
    cls = jsonschema.validators.validator_for(doc)
    return cls(doc)


def check_version(name: str, found_name: object, found_version: object, where: str = "record") -> None:
    """Refuse a wrong record type, a newer major version, or an older minor that needs migration."""
    if found_name != name:
        raise DataError(f"{where}: schema is {found_name!r}, expected {name!r}")
    have = parse_version(CURRENT[name])
    got = parse_version(str(found_version))
    if got[0] > have[0] or (got[0] == have[0] and got[1] > have[1]):
        raise VersionError(
            f"{where}: {name} v{found_version} is newer than this metagrasp reads (v{CURRENT[name]}); "
            f"upgrade metagrasp")
    if got != have:
        raise VersionError(
            f"{where}: {name} v{found_version} is older than v{CURRENT[name]}; run `metagrasp migrate PATH` first")


def validate(name: str, doc: dict, where: str = "record") -> None:
    """Check ``doc`` against its schema file; the error names the first bad field."""
    if not isinstance(doc, dict):
        raise DataError(f"{where}: expected a JSON object, got {type(doc).__name__}")
    check_version(name, doc.get("schema"), doc.get("schema_version", "?"), where)
    major = parse_version(doc["schema_version"])[0]
    err = jsonschema.exceptions.best_match(_validator(name, major).iter_errors(doc))
    if err is not None:
        path = ".".join(str(p) for p in err.absolute_path) or "(root)"
        raise DataError(f"{where}: field {path}: {err.message.splitlines()[0][:200]}")
