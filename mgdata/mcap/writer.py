"""Grasp episodes into MCAP files: Foxglove images and transforms plus a JSON record (docs/DESIGN.md §4).

The layout is described in :mod:`mgdata.mcap.topics`; each episode ends its own chunk, so a file
cut after :meth:`McapWriter.write` returned still holds that episode. Log times follow the time
model described in :class:`McapWriter`.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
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
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.schema import register_schema

from mgdata import __version__
from mgdata.errors import DataError
from mgdata.mcap.topics import (ANNOTATION_TOPIC, CALIBRATION_TOPIC, CAMERA_FRAME, EPISODE_TOPIC, GRIPPER_FRAME,
                                IMAGE_TOPICS, MESHES_ATTACHED, TF_TOPIC, WORLD_FRAME)
from mgdata.episode.meshes import MEDIA_TYPE, Mesh, attachment_name, encode_mesh
from mgdata.episode.records import DEPTH_FIELDS, EPISODE_SCHEMA, Episode
from mgdata.episode.schema import CURRENT, load, parse_version

__all__ = ["CHUNK_SIZE", "COMPRESSION", "EPISODE_GAP_NS", "McapWriter"]

#: Compression name → the mcap library's constant.
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
#: Large enough that the writer never cuts an episode into two chunks on its own; write() ends
#: every chunk itself, so this is an upper bound on one episode, not a buffer that fills up.
CHUNK_SIZE = 256 * 2**20
#: Empty time between one episode's interval and the next, so a viewer's timeline shows where a trial ends.
EPISODE_GAP_NS = 100_000_000
_PNG_LEVEL = [cv2.IMWRITE_PNG_COMPRESSION, 1]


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
    if field in DEPTH_FIELDS:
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


class McapWriter:
    """Writes episodes to one MCAP file; each :meth:`write` leaves the file readable up to that episode.

    ``image_encoding="raw"`` (default) stores pixels as they are and lets the zstd chunk compression
    shrink them (≈2 ms per 224² episode on one core); ``"png"`` writes lossless
    ``foxglove.CompressedImage`` for tools that want encoded images, ≈4× slower and, after zstd, not
    smaller on synthetic images. The file is opened and written only by this object; use one writer
    per file (MCAP files cannot be appended to).

    Time model: each episode owns the interval [start, end] of the file's timeline, after the
    previous one's: ``start = max(episode.stamp_ns, previous end + EPISODE_GAP_NS)`` (the first at
    its stamp), ``end = start + trajectory.t_ns[-1]``. The pre images, calibration, annotation and
    camera transform are at ``start``, the gripper transforms at ``start + t_ns``, the post images
    and the ``/episode`` record at ``end``; log time, publish time and every message's own
    ``timestamp`` are that time, and the file holds the messages of a chunk in that order. So on
    every channel log times never decrease from chunk to chunk and no two chunks' time ranges
    overlap (what ``rerun mcap check`` asks), and time-ordered playback shows one trial after
    another. The wall clock stays in the record's ``stamp_ns``; the timeline runs ahead of it only
    where simulated trajectories outlast the wall time between trials. The same episodes in the same
    order get the same times in any file, so a repaired or converted log keeps its timeline.

    Meshes: given ``meshes`` (content hash → :class:`~mgdata.episode.meshes.Mesh`), the file carries the
    meshes of its episodes' objects: each distinct one once, as an attachment written just before the
    chunk of the first episode that names it, logged at that episode's start (so a file cut after an
    episode holds its meshes too). The file says so in its ``metagrasp`` metadata (``meshes:
    attached``); an episode naming a hash that ``meshes`` lacks is refused before anything is written.
    """

    def __init__(self, path: str | os.PathLike, *, image_encoding: str = "raw", compression: str = "zstd",
                 meshes: Mapping[str, Mesh] | None = None):
        if image_encoding not in ("raw", "png"):
            raise DataError(f"image_encoding: {image_encoding!r} is not 'raw' or 'png'")
        if compression not in COMPRESSION:
            raise DataError(f"compression: {compression!r} is not one of {', '.join(COMPRESSION)}")
        if not hasattr(Writer, "flush"):  # added in mcap 1.6; without it a chunk cannot be ended per episode
            raise DataError("McapWriter needs mcap >= 1.6 (Writer.flush); run `pip install -U mcap`")
        self.path = Path(path)
        self._png = image_encoding == "png"
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=CHUNK_SIZE, compression=COMPRESSION[compression],
                              enable_crcs=True, enable_data_crcs=True)
        self._writer.start(profile="", library=f"metagrasp/{__version__} {LIBRARY_IDENTIFIER}")
        meta = {"schema": EPISODE_SCHEMA, "schema_version": CURRENT[EPISODE_SCHEMA],
                "software_version": __version__, "image_encoding": image_encoding}
        self._writer.add_metadata("metagrasp", meta if meshes is None else {**meta, "meshes": MESHES_ATTACHED})
        self._meshes = meshes
        self._attached: set[str] = set()
        self.mesh_bytes = 0  # attachment payload bytes written, for the size overhead
        self._channels: dict[str, int] = {}
        self._sequence: Counter[str] = Counter()
        self._free_ns = 0  # the earliest time the next episode's interval may start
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
        t0 = max(int(episode.stamp_ns), self._free_ns)
        # Encode and serialize everything before the first add: a failure leaves nothing half-written.
        attachments = self._new_meshes(episode)
        messages = [(topic, ns, msg, _serialize(msg)) for topic, ns, msg in self._messages(episode, t0)]
        for key, data in attachments:
            self._writer.add_attachment(create_time=t0, log_time=t0, name=attachment_name(key), media_type=MEDIA_TYPE,
                                        data=data)
            self._attached.add(key)
            self.mesh_bytes += len(data)
        for topic, ns, msg, data in messages:
            self._writer.add_message(self._channel(topic, msg), log_time=ns, publish_time=ns, data=data,
                                     sequence=self._sequence[topic])
            self._sequence[topic] += 1
        self._writer.flush()  # ends the chunk, writes its message index and flushes the file
        self._free_ns = messages[-1][1] + EPISODE_GAP_NS
        self.written += 1

    def _new_meshes(self, episode: Episode) -> list[tuple[str, bytes]]:
        """(hash, payload) of the meshes ``episode`` names that the file does not hold yet."""
        if self._meshes is None:
            return []
        out = []
        for obj in episode.objects:
            key = obj.mesh_hash
            if key in self._attached or any(k == key for k, _ in out):
                continue
            mesh = self._meshes.get(key)
            if mesh is None:
                raise DataError(f"{self.path}: episode {episode.episode_id} object {obj.id!r} has mesh {key[:16]}, "
                                "which the writer was not given; this file carries its meshes")
            out.append((key, encode_mesh(mesh)))
        return out

    def _messages(self, ep: Episode, t0: int) -> list[tuple[str, int, object]]:
        """(topic, log time, message) in file order, which is time order, for the interval starting at ``t0``."""
        traj = ep.trajectory
        end = t0 + (int(traj.t_ns[-1]) if len(traj.t_ns) else 0)
        images = [(field, topic, getattr(ep, field)) for field, topic in IMAGE_TOPICS.items()]
        out: list[tuple[str, int, object]] = []
        for field, topic, arr in images:
            if arr is not None and not field.startswith("post"):
                out.append((topic, t0, _encode_image(field, arr, t0, self._png)))
        cam = ep.camera
        out.append((CALIBRATION_TOPIC, t0, _calibration(ep, t0)))
        out.append((ANNOTATION_TOPIC, t0, _annotation(ep, t0)))
        out.append((TF_TOPIC, t0, _transform(t0, CAMERA_FRAME, cam.world_T_camera[:3, 3],
                                             _quat_xyzw(cam.world_T_camera[:3, :3]))))
        for dt, pose in zip(traj.t_ns.tolist(), traj.pose):
            q = pose[3:7] / (np.linalg.norm(pose[3:7]) or 1.0)
            out.append((TF_TOPIC, t0 + dt, _transform(t0 + dt, GRIPPER_FRAME, pose[:3], (q[1], q[2], q[3], q[0]))))
        for field, topic, arr in images:
            if arr is not None and field.startswith("post"):
                out.append((topic, end, _encode_image(field, arr, end, self._png)))
        out.append((EPISODE_TOPIC, end, ep.meta()))  # last: the commit marker
        return out

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A named MCAP metadata record of string values (what a converter learned only at the end)."""
        if self._closed:
            raise DataError(f"{self.path}: writer is closed")
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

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
