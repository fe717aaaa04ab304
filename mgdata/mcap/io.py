"""Grasp episodes in MCAP files (DESIGN §4): Foxglove images and transforms plus a JSON record.

Layout of one episode, contiguous in the file and finished as one chunk of its own:

- ``/pre/rgb``, ``/pre/mask``, ``/post/rgb``, ``/post/mask`` and, when present, ``/pre/depth`` as
  ``foxglove.RawImage`` (rgb8, mono8 with the mask as 0/255, 32FC1 depth) or, with
  ``image_encoding="png"``, as lossless ``foxglove.CompressedImage`` (depth stays raw: PNG holds no
  float32);
- ``/camera_info`` (``foxglove.CameraCalibration``), ``/pre/annotations`` (the grasp drawn on the
  pre image) and ``/tf`` (``foxglove.FrameTransform``: world → camera, world → gripper for every
  trajectory point) — for viewers only, the reader ignores them;
- ``/episode``: :meth:`Episode.meta` as JSON under the JSON Schema ``schemas/grasp_episode/1.json``,
  written last, so it is the episode's commit marker: the reader keeps an episode only once it has
  seen this message, and a file cut anywhere yields exactly the episodes committed before the cut.

The reader walks the file in file order with the non-seeking stream reader (log times of
neighbouring episodes may overlap; file order is the truth) and rebuilds bit-exact episodes.
"""

from __future__ import annotations

import json
import math
import os
import struct
import warnings
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import zstandard
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CircleAnnotation_pb2 import CircleAnnotation
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.schema import register_schema

from mgdata import __version__
from mgdata.errors import DataError
from mgdata.records import EPISODE_SCHEMA, Episode
from mgdata.schema import CURRENT, load, parse_version

__all__ = ["McapWriter", "McapReader", "read_mcap", "mcap_summary", "TruncatedMcapWarning",
           "EPISODE_TOPIC", "IMAGE_TOPICS"]

EPISODE_TOPIC = "/episode"
#: Episode image field → topic.
IMAGE_TOPICS = {"pre_rgb": "/pre/rgb", "pre_mask": "/pre/mask", "post_rgb": "/post/rgb",
                "post_mask": "/post/mask", "depth": "/pre/depth"}
TF_TOPIC = "/tf"
CALIBRATION_TOPIC = "/camera_info"
ANNOTATION_TOPIC = "/pre/annotations"
WORLD_FRAME, CAMERA_FRAME, GRIPPER_FRAME = "world", "camera", "gripper"

_MAGIC = b"\x89MCAP0\r\n"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
# Large enough that the writer never cuts an episode into two chunks on its own; write() ends
# every chunk itself, so this is an upper bound on one episode, not a buffer that fills up.
_CHUNK_SIZE = 256 * 2**20
_PNG_LEVEL = [cv2.IMWRITE_PNG_COMPRESSION, 1]
# What the mcap stream reader raises on bytes that stop mid-record or do not decode.
_READ_ERRORS = (McapError, struct.error, zstandard.ZstdError, ValueError, EOFError, RuntimeError)


class TruncatedMcapWarning(UserWarning):
    """The file ends before its MCAP footer (a crash or a partial copy); the complete prefix was read."""


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _quat_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion of a rotation matrix (Shepperd: divides by the largest term, so no angle is unstable)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    diag = [tr, R[0, 0], R[1, 1], R[2, 2]]
    k = int(np.argmax(diag))
    s = 2.0 * math.sqrt(max(1.0 + 2.0 * diag[k] - tr, 1e-300))
    if k == 0:
        q = ((R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4)
    elif k == 1:
        q = (s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s)
    elif k == 2:
        q = ((R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s)
    else:
        q = ((R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s)
    n = math.sqrt(sum(c * c for c in q))
    return tuple(float(c / n) for c in q)


def _transform(ns: int, child: str, xyz, quat_xyzw) -> FrameTransform:
    x, y, z, w = quat_xyzw
    return FrameTransform(timestamp=_stamp(ns), parent_frame_id=WORLD_FRAME, child_frame_id=child,
                          translation=Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                          rotation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))


def _encode_image(field: str, arr: np.ndarray, ns: int, png: bool):
    """One image as a Foxglove message; masks become 0/255 so viewers show them."""
    h, w = arr.shape[:2]
    if field == "depth":
        return RawImage(timestamp=_stamp(ns), frame_id=CAMERA_FRAME, width=w, height=h, encoding="32FC1",
                        step=4 * w, data=np.ascontiguousarray(arr, "<f4").tobytes())
    is_rgb = field.endswith("rgb")
    pixels = np.ascontiguousarray(arr) if is_rgb else np.multiply(arr, 255, dtype=np.uint8)
    if png:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR) if is_rgb else pixels, _PNG_LEVEL)
        if not ok:
            raise DataError(f"{field}: PNG encoding failed")
        return CompressedImage(timestamp=_stamp(ns), frame_id=CAMERA_FRAME, format="png", data=buf.tobytes())
    return RawImage(timestamp=_stamp(ns), frame_id=CAMERA_FRAME, width=w, height=h,
                    encoding="rgb8" if is_rgb else "mono8", step=(3 if is_rgb else 1) * w, data=pixels.tobytes())


def _decode_image(field: str, schema: Schema | None, data: bytes, where: str) -> np.ndarray:
    """The inverse of :func:`_encode_image`; any other encoding is refused, never guessed."""
    name = schema.name if schema is not None else None
    want = "32FC1" if field == "depth" else "rgb8" if field.endswith("rgb") else "mono8"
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
    elif name == "foxglove.CompressedImage" and field != "depth":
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


class McapWriter:
    """Writes episodes to one MCAP file; each :meth:`write` leaves the file readable up to that episode.

    ``image_encoding="raw"`` (default) stores pixels as they are and lets the zstd chunk compression
    shrink them (≈2 ms per 224² episode on one core); ``"png"`` writes lossless
    ``foxglove.CompressedImage`` for tools that want encoded images, ≈4× slower and, after zstd, not
    smaller on synthetic images. The file is opened and written only by this object; use one writer
    per file (MCAP files cannot be appended to).
    """

    def __init__(self, path: str | os.PathLike, *, image_encoding: str = "raw", compression: str = "zstd"):
        if image_encoding not in ("raw", "png"):
            raise DataError(f"image_encoding: {image_encoding!r} is not 'raw' or 'png'")
        if compression not in _COMPRESSION:
            raise DataError(f"compression: {compression!r} is not one of {', '.join(_COMPRESSION)}")
        if not hasattr(Writer, "flush"):  # added in mcap 1.6; without it a chunk cannot be ended per episode
            raise DataError("McapWriter needs mcap >= 1.6 (Writer.flush); run `pip install -U mcap`")
        self.path = Path(path)
        self._png = image_encoding == "png"
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=_CHUNK_SIZE, compression=_COMPRESSION[compression],
                              enable_crcs=True, enable_data_crcs=True)
        self._writer.start(profile="", library=f"metagrasp/{__version__} {LIBRARY_IDENTIFIER}")
        self._writer.add_metadata("metagrasp", {"schema": EPISODE_SCHEMA, "schema_version": CURRENT[EPISODE_SCHEMA],
                                                "software_version": __version__, "image_encoding": image_encoding})
        self._channels: dict[str, int] = {}
        self._sequence: Counter[str] = Counter()
        self._closed = False
        self.written = 0
        self._file.flush()

    def __enter__(self) -> "McapWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _channel(self, topic: str, message: dict | object) -> int:
        """Channel of ``topic``, registered on first use so a file without depth has no depth topic."""
        if topic not in self._channels:
            if isinstance(message, dict):
                doc = load(EPISODE_SCHEMA, parse_version(CURRENT[EPISODE_SCHEMA])[0])
                schema_id = self._writer.register_schema(EPISODE_SCHEMA, SchemaEncoding.JSONSchema,
                                                         json.dumps(doc).encode())
                encoding = MessageEncoding.JSON
            else:
                schema_id = register_schema(self._writer, type(message))
                encoding = MessageEncoding.Protobuf
            self._channels[topic] = self._writer.register_channel(topic, encoding, schema_id)
        return self._channels[topic]

    def write(self, episode: Episode) -> None:
        """Append one episode and end its chunk on disk, so a crash later cannot lose it."""
        if self._closed:
            raise DataError(f"{self.path}: writer is closed")
        # Encode and serialize everything before the first add: a failure leaves nothing half-written.
        messages = [(topic, ns, msg, _serialize(msg)) for topic, ns, msg in self._messages(episode)]
        for topic, ns, msg, data in messages:
            self._writer.add_message(self._channel(topic, msg), log_time=ns, publish_time=ns, data=data,
                                     sequence=self._sequence[topic])
            self._sequence[topic] += 1
        self._writer.flush()  # ends the chunk, writes its message index and flushes the file
        self.written += 1

    def _messages(self, ep: Episode) -> list[tuple[str, int, object]]:
        """(topic, log time, message) in file order; log times start at the episode's stamp."""
        t0 = int(ep.stamp_ns)
        out: list[tuple[str, int, object]] = []
        for field, topic in IMAGE_TOPICS.items():
            arr = getattr(ep, field)
            if arr is not None:
                out.append((topic, t0, _encode_image(field, arr, t0, self._png)))
        cam = ep.camera
        out.append((CALIBRATION_TOPIC, t0, _calibration(ep, t0)))
        out.append((ANNOTATION_TOPIC, t0, _annotation(ep, t0)))
        out.append((TF_TOPIC, t0, _transform(t0, CAMERA_FRAME, cam.world_T_camera[:3, 3],
                                             _quat_xyzw(cam.world_T_camera[:3, :3]))))
        traj = ep.trajectory
        for dt, pose in zip(traj.t_ns.tolist(), traj.pose):
            q = pose[3:7] / (np.linalg.norm(pose[3:7]) or 1.0)
            out.append((TF_TOPIC, t0 + dt, _transform(t0 + dt, GRIPPER_FRAME, pose[:3], (q[1], q[2], q[3], q[0]))))
        end = t0 + (int(traj.t_ns[-1]) if len(traj.t_ns) else 0)
        out.append((EPISODE_TOPIC, end, ep.meta()))  # last: the commit marker
        return out

    def close(self) -> None:
        """Write the summary (indexes, statistics) and the footer; a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()


def _serialize(msg: dict | object) -> bytes:
    if isinstance(msg, dict):
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    return msg.SerializeToString()


def _calibration(ep: Episode, ns: int) -> CameraCalibration:
    K = ep.camera.K
    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(timestamp=_stamp(ns), frame_id=CAMERA_FRAME, width=ep.camera.width,
                             height=ep.camera.height, distortion_model="plumb_bob", D=[0.0] * 5,
                             K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())


def _annotation(ep: Episode, ns: int) -> ImageAnnotations:
    """The grasp on the pre image: closing line along the grasp angle (pixel axes) and its centre.

    The line length is schematic (a fifth of the image), not the finger opening.
    """
    g = ep.grasp
    half = max(ep.camera.width, ep.camera.height) / 10
    du, dv = half * math.cos(g.angle), half * math.sin(g.angle)
    color = Color(r=0.1, g=0.9, b=0.2, a=1.0) if g.success else Color(r=0.95, g=0.2, b=0.1, a=1.0)
    line = PointsAnnotation(timestamp=_stamp(ns), type=PointsAnnotation.LINE_LIST, thickness=2, outline_color=color,
                            points=[Point2(x=g.u - du, y=g.v - dv), Point2(x=g.u + du, y=g.v + dv)])
    centre = CircleAnnotation(timestamp=_stamp(ns), position=Point2(x=g.u, y=g.v), diameter=6, thickness=2,
                              outline_color=color, fill_color=color)
    return ImageAnnotations(points=[line], circles=[centre])


class _Scan:
    """The records of an MCAP file in file order, stopping cleanly where a cut file ends.

    After iteration ``truncated`` says whether the footer was missing and ``end`` is the byte
    where reading stopped. A read error before the end of the file is damage, not a cut: it raises.
    """

    def __init__(self, path: Path):
        self.path, self.truncated, self.end, self.chunks = path, False, 0, 0
        self.schemas: dict[int, Schema] = {}  # filled as the scan goes: every reader needs them
        self.channels: dict[int, Channel] = {}

    def __iter__(self) -> Iterator[object]:
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(len(_MAGIC))
            if head != _MAGIC[:len(head)]:
                raise DataError(f"{self.path} is not an MCAP file")
            if len(head) < len(_MAGIC):  # cut inside the magic: a file that never got a record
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
                self.chunks += isinstance(record, Chunk)
                for rec in inner:
                    if isinstance(rec, Schema):
                        self.schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        self.channels[rec.id] = rec
                    yield rec


class McapReader:
    """Episodes of an MCAP file written by :class:`McapWriter`, in the order they were written.

    ``truncated`` is known once :meth:`episodes` has run to the end (``None`` before).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise DataError(f"{self.path}: no such file")
        with open(self.path, "rb") as f:
            head = f.read(len(_MAGIC))
        if head != _MAGIC[:len(head)]:
            raise DataError(f"{self.path} is not an MCAP file")
        self.truncated: bool | None = None

    def __iter__(self) -> Iterator[Episode]:
        return self.episodes()

    def episodes(self) -> Iterator[Episode]:
        """Yield every committed episode; warn once if the file was cut, naming how many were recovered."""
        scan = _Scan(self.path)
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
        self.truncated = scan.truncated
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


def _summary_from_footer(path: Path) -> dict | None:
    """The summary the writer left at close, or ``None`` if the file has no intact footer."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(_MAGIC):
            return None
        f.seek(-len(_MAGIC), os.SEEK_END)
        if f.read() != _MAGIC:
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
    scan = _Scan(path)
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
