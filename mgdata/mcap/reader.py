"""Grasp episodes out of MCAP files, bit-exact, also from a file cut by a crash (docs/DESIGN.md §4).

The reader walks the file in file order with the non-seeking stream reader (file order is the
truth: in files written before the writer's time model, log times of neighbouring episodes
overlap) and keeps an episode once its ``/episode`` message, the commit marker, has been read
(layout: :mod:`mgdata.mcap.topics`). The same walk finds whether the file keeps the time model
(:class:`TimeOrder`).
"""

from __future__ import annotations

import json
import os
import struct
import warnings
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import zstandard
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from mgdata.errors import DataError
from mgdata.mcap.topics import EPISODE_TOPIC, IMAGE_TOPICS, MAGIC, MESHES_ATTACHED
from mgdata.episode.meshes import ATTACHMENT_PREFIX, MEDIA_TYPE, Mesh, decode_mesh
from mgdata.episode.records import DEPTH_FIELDS, Episode

__all__ = ["McapReader", "MeshAttachments", "Scan", "TimeOrder", "TruncatedMcapWarning", "has_footer", "mcap_summary",
           "read_mcap", "read_meshes"]

# What the mcap stream reader raises on bytes that stop mid-record or do not decode.
_READ_ERRORS = (McapError, struct.error, zstandard.ZstdError, ValueError, EOFError, RuntimeError)


class TruncatedMcapWarning(UserWarning):
    """The file ends before its MCAP footer (a crash or a partial copy); the complete prefix was read."""


def _decode_image(field: str, schema: Schema | None, data: bytes, where: str) -> np.ndarray:
    """The inverse of the writer's image encoding; any other encoding is refused, never guessed."""
    name = schema.name if schema is not None else None
    want = "32FC1" if field in DEPTH_FIELDS else "rgb8" if field.endswith("rgb") else "mono8"
    if name == "foxglove.RawImage":
        msg = RawImage.FromString(data)
        if msg.encoding != want:
            raise DataError(f"{where}: {field} has encoding {msg.encoding!r}, expected {want!r}")
        h, w = msg.height, msg.width
        dtype, shape = {"32FC1": (np.dtype("<f4"), (h, w)), "rgb8": (np.dtype(np.uint8), (h, w, 3)),
                        "mono8": (np.dtype(np.uint8), (h, w))}[want]
        row = int(np.prod(shape[1:])) * dtype.itemsize
        if msg.step < row or len(msg.data) != msg.step * h:
            raise DataError(f"{where}: {field} holds {len(msg.data)} bytes, not {h} rows of {msg.step}")
        rows = np.frombuffer(msg.data, np.uint8).reshape(h, msg.step)[:, :row]
        arr = rows.copy().view(dtype).reshape(shape).astype(np.float32 if want == "32FC1" else np.uint8, copy=False)
    elif name == "foxglove.CompressedImage" and field not in DEPTH_FIELDS:
        msg = CompressedImage.FromString(data)
        if msg.format != "png":
            raise DataError(f"{where}: {field} is {msg.format!r}, only lossless png is read")
        arr = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if arr is None or arr.dtype != np.uint8 or arr.ndim != (3 if want == "rgb8" else 2):
            raise DataError(f"{where}: {field} is not a valid 8-bit {'colour' if want == 'rgb8' else 'grey'} PNG")
        if want == "rgb8":
            arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    else:
        raise DataError(f"{where}: {field} has schema {name!r}, expected foxglove.RawImage or CompressedImage")
    return arr if want != "mono8" else arr != 0


@dataclass
class TimeOrder:
    """How a file's log times sit on its timeline, as ``rerun mcap check`` and ``rerun mcap info`` judge it.

    ``unordered`` counts, per topic, the chunks that start before an earlier chunk (in file order)
    of that topic ended; ``overlapping`` says whether any two chunks' time ranges overlap. Files
    written under :class:`~mgdata.mcap.writer.McapWriter`'s time model have neither.
    """

    chunks: dict[str, int]
    unordered: dict[str, int]
    overlapping: bool

    @property
    def ok(self) -> bool:
        return not self.unordered and not self.overlapping

    def line(self) -> str:
        """The findings in a few words, e.g. ``/tf unordered in 5 of 6 chunks; chunk time ranges overlap``."""
        out = [f"{topic} unordered in {n} of {self.chunks[topic]} chunks" for topic, n in self.unordered.items()]
        return "; ".join(out + ["chunk time ranges overlap"] * self.overlapping)


class Scan:
    """The records of an MCAP file in file order, stopping cleanly where a cut file ends.

    After iteration ``truncated`` says whether the footer was missing and ``end`` is the byte
    where reading stopped. A read error before the end of the file is damage, not a cut: it raises.
    :meth:`time_order` judges the log times of the part read.
    """

    def __init__(self, path: Path):
        self.path, self.truncated, self.end, self.chunks = path, False, 0, 0
        self.schemas: dict[int, Schema] = {}  # filled as the scan goes: every reader needs them
        self.channels: dict[int, Channel] = {}
        self._latest: dict[int, int] = {}  # channel → largest log time in the chunks before
        self._in_chunks: Counter[int] = Counter()
        self._unordered: Counter[int] = Counter()
        self._ranges: list[tuple[int, int]] = []

    def __iter__(self) -> Iterator[object]:
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(len(MAGIC))
            if head != MAGIC[:len(head)]:
                raise DataError(f"{self.path} is not an MCAP file")
            if len(head) < len(MAGIC):  # cut inside the magic: a file that never got a record
                self.truncated, self.end = True, len(head)
                return
            f.seek(0)
            records = StreamReader(f, emit_chunks=True, validate_crcs=True).records
            while True:
                try:
                    record = next(records)
                    inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
                except StopIteration:  # after the footer and the closing magic
                    self.end = f.tell()
                    return
                except _READ_ERRORS as e:
                    self.end = f.tell()
                    if self.end < size:
                        raise DataError(f"{self.path}: damaged MCAP data before byte {self.end}: {e}") from None
                    self.truncated = True
                    return
                if isinstance(record, Chunk):
                    self.chunks += 1
                    self._order(record, inner)
                for rec in inner:
                    if isinstance(rec, Schema):
                        self.schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        self.channels[rec.id] = rec
                    yield rec

    def _order(self, chunk: Chunk, inner: list) -> None:
        """Note the chunk's range and, per channel, whether it starts before an earlier chunk ended."""
        span: dict[int, list[int]] = {}
        for rec in inner:
            if isinstance(rec, Message):
                lo_hi = span.get(rec.channel_id)
                if lo_hi is None:
                    span[rec.channel_id] = [rec.log_time, rec.log_time]
                else:
                    lo_hi[0], lo_hi[1] = min(lo_hi[0], rec.log_time), max(lo_hi[1], rec.log_time)
        if not span:
            return
        self._ranges.append((chunk.message_start_time, chunk.message_end_time))
        for cid, (lo, hi) in span.items():
            latest = self._latest.get(cid)
            self._unordered[cid] += latest is not None and lo < latest
            self._in_chunks[cid] += 1
            self._latest[cid] = hi if latest is None else max(latest, hi)

    def time_order(self) -> TimeOrder:
        """The time order of the chunks read so far (see :class:`TimeOrder`)."""
        topic = {cid: ch.topic for cid, ch in self.channels.items()}
        chunks: Counter[str] = Counter()
        unordered: Counter[str] = Counter()
        for cid, n in self._in_chunks.items():
            chunks[topic.get(cid, str(cid))] += n
            unordered[topic.get(cid, str(cid))] += self._unordered[cid]
        end, overlapping = None, False
        for lo, hi in sorted(self._ranges):
            overlapping |= end is not None and lo < end
            end = hi if end is None else max(end, hi)
        return TimeOrder(dict(chunks), {t: n for t, n in unordered.items() if n}, overlapping)


class McapReader:
    """Episodes of an MCAP file written by :class:`McapWriter`, in the order they were written.

    ``truncated`` and ``time_order`` (a :class:`TimeOrder`) are known once :meth:`episodes` has run
    to the end (``None`` before).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise DataError(f"{self.path}: no such file")
        with open(self.path, "rb") as f:
            head = f.read(len(MAGIC))
        if head != MAGIC[:len(head)]:
            raise DataError(f"{self.path} is not an MCAP file")
        self.truncated: bool | None = None
        self.time_order: TimeOrder | None = None

    def __iter__(self) -> Iterator[Episode]:
        return self.episodes()

    def episodes(self) -> Iterator[Episode]:
        """Yield every committed episode; warn once if the file was cut, naming how many were recovered."""
        scan = Scan(self.path)
        pending: dict[str, np.ndarray] = {}
        fields = {topic: field for field, topic in IMAGE_TOPICS.items()}
        n = 0
        for record in scan:
            if isinstance(record, Message):
                where = f"{self.path} episode #{n}"
                channel = scan.channels.get(record.channel_id)
                if channel is None:
                    raise DataError(f"{where}: message on channel {record.channel_id}, which was never declared")
                if channel.topic == EPISODE_TOPIC:
                    try:
                        meta = json.loads(record.data)
                    except ValueError as e:
                        raise DataError(f"{where}: /episode is not valid JSON ({e})") from None
                    episode = Episode.from_meta(meta, pending, where)
                    pending = {}
                    n += 1
                    yield episode
                elif channel.topic in fields:
                    field = fields[channel.topic]
                    if field in pending:
                        raise DataError(f"{where}: two {channel.topic} messages without an /episode between them")
                    pending[field] = _decode_image(field, scan.schemas.get(channel.schema_id), record.data, where)
        self.truncated, self.time_order = scan.truncated, scan.time_order()
        if scan.truncated:
            lost = f"; the episode in flight ({len(pending)} images) is lost" if pending else ""
            warnings.warn(f"{self.path}: MCAP file is truncated at byte {scan.end} (no footer); "
                          f"recovered {n} complete episodes{lost}", TruncatedMcapWarning, stacklevel=2)
        elif pending:
            warnings.warn(f"{self.path}: {len(pending)} images after the last /episode belong to no episode",
                          stacklevel=2)

    def count(self) -> int:
        """Number of committed episodes, from the summary when the file has one (no chunk is read)."""
        return mcap_summary(self.path)["episodes"]


def read_mcap(path: str | os.PathLike) -> Iterator[Episode]:
    """Iterate the episodes of ``path`` (see :class:`McapReader`); a non-MCAP file fails at once."""
    return McapReader(path).episodes()


def has_footer(path: str | os.PathLike) -> bool:
    """Whether an MCAP file ends in its closing magic: one cut by a crash or a partial copy does not."""
    with open(path, "rb") as f:
        return _ends_in_magic(f)


def _ends_in_magic(f) -> bool:
    f.seek(0, os.SEEK_END)
    if f.tell() < 2 * len(MAGIC):
        return False
    f.seek(-len(MAGIC), os.SEEK_END)
    return f.read() == MAGIC


def _summary_from_footer(path: Path) -> dict | None:
    """The summary the writer left at close, or ``None`` if the file has no intact footer."""
    with open(path, "rb") as f:
        if not _ends_in_magic(f):
            return None
        f.seek(0)
        try:
            reader = SeekingReader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None
            stats = summary.statistics
            topics = {}
            for cid, ch in summary.channels.items():
                schema = summary.schemas.get(ch.schema_id)
                topics[ch.topic] = {"schema": schema.name if schema else "", "message_encoding": ch.message_encoding,
                                    "messages": topics.get(ch.topic, {}).get("messages", 0)
                                    + stats.channel_message_counts.get(cid, 0)}
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            library = reader.get_header().library
        except _READ_ERRORS:
            return None
    return {"messages": stats.message_count, "chunks": stats.chunk_count, "topics": topics, "metadata": metadata,
            "library": library, "start_ns": stats.message_start_time if stats.message_count else None,
            "end_ns": stats.message_end_time if stats.message_count else None}


def _summary_from_scan(path: Path) -> dict:
    """The same facts gathered by reading every record, for a file that lost its footer."""
    scan = Scan(path)
    counts: Counter[int] = Counter()
    metadata, library, times = {}, "", []
    for record in scan:
        if isinstance(record, Message):
            counts[record.channel_id] += 1
            times.append(record.log_time)
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Header):
            library = record.library
    topics: dict[str, dict] = {}
    for cid, ch in scan.channels.items():
        schema = scan.schemas.get(ch.schema_id)
        entry = topics.setdefault(ch.topic, {"schema": schema.name if schema else "",
                                             "message_encoding": ch.message_encoding, "messages": 0})
        entry["messages"] += counts[cid]
    return {"messages": sum(counts.values()), "chunks": scan.chunks, "topics": topics, "metadata": metadata,
            "library": library, "start_ns": min(times, default=None), "end_ns": max(times, default=None),
            "truncated": scan.truncated}


def mcap_summary(path: str | os.PathLike) -> dict:
    """Episode count, topics with message counts, time range and whether the file was cut.

    Cheap for a closed file (reads only the footer's summary); a truncated file is scanned, which
    decompresses its chunks but decodes no image.
    """
    path = Path(path)
    McapReader(path)  # the same one-line errors for a missing or foreign file
    info = _summary_from_footer(path)
    if info is None:
        info = _summary_from_scan(path)
    else:
        info["truncated"] = False
    info["episodes"] = info["topics"].get(EPISODE_TOPIC, {}).get("messages", 0)
    info["path"] = str(path)
    return info


@dataclass
class MeshAttachments:
    """The meshes an MCAP file carries (content hash → :class:`~mgdata.episode.meshes.Mesh`), and whether the
    file says it carries every mesh its episodes name (``declared``; files written before, or without
    meshes, carry none)."""

    path: Path
    declared: bool
    meshes: dict[str, Mesh]
    payload_bytes: int = 0


def read_meshes(path: str | os.PathLike) -> MeshAttachments:
    """Every mesh attachment of ``path``, decoded and checked (:func:`mgdata.episode.meshes.decode_mesh`).

    A closed file is read by its summary's attachment index (only the attachments are read); a file
    without an intact footer is scanned. A corrupt payload is one :class:`DataError` naming the mesh.
    """
    path = Path(path)
    McapReader(path)  # the same one-line errors for a missing or foreign file
    records = _indexed_attachments(path)
    if records is None:
        records = [r for r in Scan(path) if isinstance(r, (Attachment, Metadata))]
    declared, meshes, size = False, {}, 0
    for record in records:
        if isinstance(record, Metadata):
            declared |= record.name == "metagrasp" and record.metadata.get("meshes") == MESHES_ATTACHED
        elif record.media_type == MEDIA_TYPE and record.name.startswith(ATTACHMENT_PREFIX):
            key = record.name[len(ATTACHMENT_PREFIX):]
            if key in meshes:
                raise DataError(f"{path}: mesh {key[:16]} is attached twice")
            meshes[key] = decode_mesh(record.data, key, str(path))
            size += len(record.data)
    return MeshAttachments(path, declared, meshes, size)


def _indexed_attachments(path: Path) -> list | None:
    """The metadata and attachment records of a closed file, by its summary; ``None`` without one."""
    if _summary_from_footer(path) is None:
        return None
    with open(path, "rb") as f:
        try:
            reader = SeekingReader(f)
            return [*reader.iter_metadata(), *reader.iter_attachments()]
        except _READ_ERRORS as e:
            raise DataError(f"{path}: damaged MCAP attachment or metadata ({e})") from None
