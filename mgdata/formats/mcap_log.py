"""MCAP logs (the collector's recording, docs/DESIGN.md §4) as a registered format.

Read, written, validated, migrated and asked for its mesh attachments here; a URL is read from a local copy
because the reader seeks. Validation checks the log times against the writer's time model
(:class:`mgdata.mcap.TimeOrder`: an older file that breaks it reads the same, so that is a remark)
and, for a file that carries its meshes, each mesh and that every object finds its own.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Callable, Iterator

from mcap.records import Attachment, Message, Metadata
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from mgdata.files import remote
from mgdata.errors import DataError
from mgdata.formats.registry import Format, Migration, WriteOptions, register_format, remote_head
from mgdata.formats.report import Report, check_angle, count_episode, listed
from mgdata.mcap import (EPISODE_TOPIC, McapReader, McapWriter, Scan, TruncatedMcapWarning, has_footer, read_mcap,
                         read_meshes)
from mgdata.mcap.topics import MAGIC
from mgdata.mcap.writer import CHUNK_SIZE, EPISODE_GAP_NS
from mgdata.episode.records import EPISODE_SCHEMA, Episode
from mgdata.episode.schema import CURRENT, load, parse_version

__all__ = ["MCAP_LOG", "MCAP_MAGIC", "mcap_is_cut", "mcap_version", "rewrite_mcap"]

MCAP_MAGIC = MAGIC


def sniff(path: str) -> bool:
    """Whether ``path`` starts with the MCAP magic."""
    if remote.is_remote(path):
        return remote_head(path, len(MAGIC)) == MAGIC
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def read(path: str) -> Iterator[Episode]:
    """Every episode of the log, in order."""
    if remote.is_remote(path):
        with remote.local_copy(path) as local:
            yield from read_mcap(local)
    else:
        yield from read_mcap(path)


def write(target: str, episodes: Iterator[Episode], options: WriteOptions) -> int:
    """A new log of ``episodes``; late attributes go into the metadata record ``metagrasp.convert``."""
    n = 0
    with McapWriter(target, meshes=options.meshes) as w:
        for ep in episodes:
            w.write(ep)
            n += 1
        extra = options.late()
        if extra:
            w.add_metadata("metagrasp.convert", {k: json.dumps(v) for k, v in extra.items()})
    return n


def validate(path: str, report: Report) -> None:
    """Fill ``report`` for the log at ``path`` (local or URL)."""
    if remote.is_remote(path):
        _validate_remote(path, report)
    else:
        _validate_local(path, report)


def _validate_remote(url: str, report: Report) -> None:
    """An MCAP file at a URL, checked in a local copy (the reader seeks); the report names the URL."""
    with remote.local_copy(url) as local:
        try:
            _validate_local(local, report)
        except DataError as e:
            raise DataError(str(e).replace(local, url)) from None
        finally:
            for items in (report.bad, report.damaged, report.notes, report.remarks):
                items[:] = [text.replace(local, url) for text in items]


def _validate_local(path: str, report: Report) -> None:
    reader = McapReader(path)
    ids: set[int] = set()
    try:
        meshes = read_meshes(path)
    except DataError as e:  # a damaged mesh: said first, whatever else the episode read finds
        if " mesh" not in str(e):
            raise
        report.damaged.append(str(e).removeprefix(f"{path}: "))
        meshes = None
    missing: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TruncatedMcapWarning)
        try:
            for n, ep in enumerate(reader.episodes()):
                report.episodes += 1
                count_episode(report, ep.episode_id, ep.label, ids)
                check_angle(report, f"#{n}", ep)
                if meshes is not None and meshes.declared:
                    missing += [f"#{n} {o.id} ({o.mesh_hash[:16]})" for o in ep.objects
                                if o.mesh_hash not in meshes.meshes]
        except DataError as e:
            if not report.damaged:
                raise
            raise DataError("; ".join([*report.damaged, str(e).removeprefix(f"{path}: ")])) from None
    if missing:
        report.notes.append(f"{len(missing)} objects name a mesh the file does not attach although it carries its "
                            f"meshes: {listed(missing)}")
    elif meshes is not None and meshes.declared:
        report.remarks.append(f"{len(meshes.meshes)} meshes attached ({meshes.payload_bytes / 1024:.1f} KiB)")
    for w in caught:
        if issubclass(w.category, TruncatedMcapWarning):
            report.notes.append(str(w.message))
    order = reader.time_order
    if order is not None and not order.ok:  # readable all the same: a remark, not a fault
        report.remarks.append(f"log times out of order ({order.line()}): written before the time model, so "
                              f"time-ordered playback interleaves episodes; `metagrasp convert` into a new file "
                              f"puts it on the model")


def rewrite_mcap(src: str, dst: str, transform: Callable[[dict], dict], recover: bool = False) -> int:
    """Copy every record of ``src`` into ``dst``, passing each episode JSON through ``transform``; returns
    the number of episodes.

    Images and transforms are copied byte for byte; the episode channel gets the current schema
    file; a chunk ends after every episode as in :class:`mgdata.mcap.McapWriter`. The messages of
    an episode are held until its ``/episode`` record arrives, so a truncated ``src`` ends ``dst``
    after its last complete episode: with ``recover`` that is the result, without it a DataError.

    The log times follow the time model of :class:`mgdata.mcap.McapWriter` (docs/DESIGN.md §4):
    an episode's messages are written in time order and the whole episode is shifted, where it
    would overlap the previous one, to start ``EPISODE_GAP_NS`` after it. Files written before the
    time model (their trajectories ran past the next episode's start) come out with monotonic
    channels and no overlapping chunks; the stamps inside the copied payloads keep their values.
    Mesh attachments are carried over, each written before the episode it preceded.
    """
    scan = Scan(Path(src))
    channels = {}
    held: list = []  # (message, data) of the episode being read, written when its /episode arrives
    attachments: list = []  # attachments met since the last complete episode
    free = 0  # the earliest log time the next episode may start at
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
            elif isinstance(rec, Attachment):
                attachments.append(rec)
            elif isinstance(rec, Message):
                ch = scan.channels[rec.channel_id]
                if ch.topic != EPISODE_TOPIC:
                    held.append((rec, rec.data))
                    continue
                held.append((rec, json.dumps(transform(json.loads(rec.data)), separators=(",", ":")).encode()))
                held.sort(key=lambda item: item[0].log_time)  # stable: ties keep the file's order
                shift = max(0, free - held[0][0].log_time)
                for a in attachments:
                    w.add_attachment(log_time=held[0][0].log_time + shift, create_time=a.create_time, name=a.name,
                                     media_type=a.media_type, data=a.data)
                for msg, data in held:
                    _copy_message(w, scan, channels, msg, data, shift)
                free = held[-1][0].log_time + shift + EPISODE_GAP_NS
                held.clear()
                attachments.clear()
                w.flush()
                n += 1
        w.finish()
    if scan.truncated and not recover:
        raise DataError(f"{src}: truncated MCAP; recover it with `metagrasp migrate {src} --out NEW.mcap` "
                        f"(keeps every complete episode)")
    return n


def _copy_message(w, scan, channels: dict, rec, data: bytes, shift: int = 0) -> None:
    """Write one message of ``scan`` into writer ``w``, ``shift`` ns later, registering its schema and
    channel on first use."""
    ch = scan.channels[rec.channel_id]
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
    w.add_message(channels[rec.channel_id], log_time=rec.log_time + shift, publish_time=rec.publish_time + shift,
                  data=data, sequence=rec.sequence)


def mcap_is_cut(path: str) -> bool:
    """Whether an MCAP file lacks its closing magic: cut by a crash or a partial copy (read no further)."""
    return not has_footer(path)


def _cut(path: str) -> str | None:
    return "truncated MCAP (no footer)" if mcap_is_cut(path) else None


def mcap_version(path: str) -> str:
    """The episode schema version of an MCAP file, from its first episode message."""
    scan = Scan(Path(path))
    for rec in scan:
        if isinstance(rec, Message) and getattr(scan.channels.get(rec.channel_id), "topic", None) == EPISODE_TOPIC:
            doc = json.loads(rec.data)
            if doc.get("schema") != EPISODE_SCHEMA:
                raise DataError(f"{path}: episode schema is {doc.get('schema')!r}, expected {EPISODE_SCHEMA!r}")
            return str(doc.get("schema_version", "?"))
    raise DataError(f"{path}: no episodes to migrate")


def _versions(path: str) -> list[tuple[str, str]]:
    return [(EPISODE_SCHEMA, mcap_version(path))]


MCAP_LOG = register_format(Format("mcap", sniff, read=read, write=write, validate=validate, meshes=read_meshes,
                                  migrate=Migration("MCAP logs", _versions, rewrite_mcap, _cut),
                                  suffix=".mcap", seeks=True))
