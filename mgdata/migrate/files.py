"""``metagrasp migrate``: run the hops of :mod:`mgdata.migrate.hops` over a whole MCAP file or Zarr shard.

The upgraded copy is written beside the original through :func:`mgdata.atomic.atomic_path` and
renamed over it only when complete, so an interrupted migration leaves the old file as it was.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Callable, Iterator

from mgdata.atomic import atomic_path
from mgdata.errors import DataError, VersionError
from mgdata.formats import kind
from mgdata.migrate.hops import chain, upgrade
from mgdata.records import EPISODE_SCHEMA
from mgdata.schema import CURRENT, load, parse_version

__all__ = ["VersionError", "migrate_path", "rewrite_mcap"]

DATASET_SCHEMA = "metagrasp.dataset"


def migrate_path(path: str, out: str | None = None, dry_run: bool = False) -> Iterator[str]:
    """Upgrade ``path`` (in place, or into ``out``), yielding one line per step for the user."""
    fmt = kind(path)
    if fmt == "mcap":
        hops = chain(EPISODE_SCHEMA, _mcap_version(path))
        name = EPISODE_SCHEMA
    else:  # a shard's root and its episode records carry versions of their own
        attrs = _zarr_attrs(path)
        hops = (chain(DATASET_SCHEMA, str(attrs.get("schema_version", "?")))
                + chain(EPISODE_SCHEMA, _zarr_episode_version(path)))
        name = DATASET_SCHEMA
    if not hops:
        yield f"{path}: already at {name} v{CURRENT[name]}, nothing to do"
        if out:
            _copy(path, out)
            yield f"copied to {out}"
        return
    for h in hops:
        yield f"{h.schema} v{h.source} → v{h.target}: {h.why}"
    if dry_run:
        return
    target = out or path
    if out and os.path.exists(out):
        raise DataError(f"{out}: already exists; choose a new --out")
    with atomic_path(target) as tmp:
        if fmt == "mcap":
            rewrite_mcap(path, str(tmp), upgrade)
        else:
            shutil.copytree(path, tmp)
            _migrate_zarr(str(tmp))
    yield f"migrated {path} → {target} (v{CURRENT[name]})"


def rewrite_mcap(src: str, dst: str, transform: Callable[[dict], dict]) -> int:
    """Copy every record of ``src`` into ``dst``, passing each episode JSON through ``transform``.

    Images and transforms are copied byte for byte; the episode channel gets the current schema
    file; a chunk ends after every episode as in :class:`mgdata.mcap.McapWriter`.
    """
    from mcap.records import Message, Metadata
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer

    from mgdata.mcap import EPISODE_TOPIC, Scan
    from mgdata.mcap.writer import CHUNK_SIZE

    scan = Scan(Path(src))
    channels = {}
    n = 0
    with open(dst, "wb") as f:
        w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True)
        w.start(profile="", library="metagrasp migrate")
        for rec in scan:
            if isinstance(rec, Metadata):
                meta = dict(rec.metadata)
                if rec.name == "metagrasp":
                    meta["schema_version"] = CURRENT[EPISODE_SCHEMA]
                w.add_metadata(rec.name, meta)
            elif isinstance(rec, Message):
                ch = scan.channels[rec.channel_id]
                data = rec.data
                if ch.topic == EPISODE_TOPIC:
                    data = json.dumps(transform(json.loads(data)), separators=(",", ":")).encode()
                if rec.channel_id not in channels:
                    if ch.topic == EPISODE_TOPIC:
                        doc = load(EPISODE_SCHEMA, parse_version(CURRENT[EPISODE_SCHEMA])[0])
                        sid = w.register_schema(EPISODE_SCHEMA, SchemaEncoding.JSONSchema, json.dumps(doc).encode())
                        enc = MessageEncoding.JSON
                    else:
                        s = scan.schemas[ch.schema_id]
                        sid = w.register_schema(s.name, s.encoding, s.data)
                        enc = ch.message_encoding
                    channels[rec.channel_id] = w.register_channel(ch.topic, enc, sid, dict(ch.metadata))
                w.add_message(channels[rec.channel_id], log_time=rec.log_time, publish_time=rec.publish_time,
                              data=data, sequence=rec.sequence)
                if ch.topic == EPISODE_TOPIC:
                    w.flush()
                    n += 1
        w.finish()
    if scan.truncated:
        raise DataError(f"{src}: truncated MCAP; recover it first with `metagrasp convert {src} NEW.mcap`")
    return n


def _mcap_version(path: str) -> str:
    """The episode schema version of an MCAP file, from its first episode message."""
    from mcap.records import Message

    from mgdata.mcap import EPISODE_TOPIC, Scan

    scan = Scan(Path(path))
    for rec in scan:
        if isinstance(rec, Message) and getattr(scan.channels.get(rec.channel_id), "topic", None) == EPISODE_TOPIC:
            doc = json.loads(rec.data)
            if doc.get("schema") != EPISODE_SCHEMA:
                raise DataError(f"{path}: episode schema is {doc.get('schema')!r}, expected {EPISODE_SCHEMA!r}")
            return str(doc.get("schema_version", "?"))
    raise DataError(f"{path}: no episodes to migrate")


def _zarr_attrs(path: str) -> dict:
    import zarr

    try:
        attrs = dict(zarr.open_group(path, mode="r", zarr_format=3).attrs)
    except Exception as e:  # zarr raises many types for a broken store
        raise DataError(f"{path}: not a readable Zarr v3 group ({type(e).__name__})") from None
    if attrs.get("schema") != DATASET_SCHEMA:
        raise DataError(f"{path}: schema is {attrs.get('schema')!r}, expected {DATASET_SCHEMA!r}")
    return attrs


def _zarr_episode_version(path: str) -> str:
    """The episode schema version of a shard, from its first episode record (current when empty)."""
    import zarr

    group = zarr.open_group(path, mode="r", zarr_format=3)
    count = int(group.attrs.get("count", 0))
    if not count or "meta" not in group:
        return CURRENT[EPISODE_SCHEMA]
    return str(json.loads(str(group["meta"][:1][0])).get("schema_version", "?"))


def _migrate_zarr(path: str) -> None:
    """Upgrade every episode JSON, then the root attributes last (the commit order of a writer)."""
    import numpy as np
    import zarr

    group = zarr.open_group(path, mode="r+", zarr_format=3)
    attrs = dict(group.attrs)
    count = int(attrs["count"])
    meta = group["meta"]
    docs = [upgrade(json.loads(s)) for s in meta[:count]]
    if count:
        meta[:count] = np.array([json.dumps(d) for d in docs], dtype=object)
    new = upgrade(attrs)
    ids = group["episode_id"][:count]
    new["next_episode_id"] = int(ids.max()) + 1 if count else 0
    group.attrs.update(new)


def _copy(src: str, dst: str) -> None:
    if os.path.exists(dst):
        raise DataError(f"{dst}: already exists; choose a new --out")
    with atomic_path(dst) as tmp:
        (shutil.copytree if os.path.isdir(src) else shutil.copyfile)(src, tmp)
