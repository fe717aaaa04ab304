"""Object meshes as bytes: the payload of an MCAP mesh attachment (docs/DESIGN.md §4), numpy only.

A recording carries the meshes its episodes name, so a replay needs nothing else on disk. Each
distinct mesh is one attachment named ``mesh/<mesh_hash>`` (the episodes' ``SceneObject.mesh_hash``)
with media type :data:`MEDIA_TYPE`. The payload is::

    MAGIC | u32 little-endian header length | JSON header | zstd(float32 vertices | int32 faces)

The vertices are the **rendered** ones, in metres (already multiplied by ``scale``), so a reader
draws them as they are. Integrity: the header's ``payload_sha256`` covers the uncompressed vertex
and face bytes and is always checked. The content hash cannot always be recomputed from them: for a
mesh-folder object read in millimetres ``mesh_hash`` is over the file's *unscaled* vertices, which
the scaled float32 ones do not reproduce bit for bit. So the writer notes ``hashed``: ``"vertices"``
when ``mesh_hash`` is the sha256 of exactly these bytes (every embedded and procedural object, and a
mesh file in metres) and the reader then checks it too; ``"source"`` when the hash is over the
source file's own vertices (``scale`` says by how much they were scaled), which the payload sha256
stands in for.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import dataclass

import numpy as np
import zstandard

from mgdata.errors import DataError

__all__ = ["ATTACHMENT_PREFIX", "MAGIC", "MEDIA_TYPE", "Mesh", "attachment_name", "decode_mesh", "encode_mesh",
           "mesh_digest"]

MAGIC = b"MGMESH\x00\x01"
MEDIA_TYPE = "application/vnd.metagrasp.mesh"
ATTACHMENT_PREFIX = "mesh/"
_FORMAT, _VERSION = "metagrasp.mesh", 1
_ZSTD_LEVEL = 9  # meshes are small and written once per file: a better ratio is worth the ~ms


def mesh_digest(vertices: np.ndarray, faces: np.ndarray) -> str:
    """sha256 over float32 vertex and int32 face bytes: how objects' ``mesh_hash`` is computed."""
    v = np.ascontiguousarray(vertices, "<f4")
    f = np.ascontiguousarray(faces, "<i4")
    return hashlib.sha256(v.tobytes() + f.tobytes()).hexdigest()


@dataclass(frozen=True, eq=False)
class Mesh:
    """One object's render mesh: ``vertices`` (N×3, metres, object frame), ``faces`` (M×3), its content
    hash ``key``, the ``scale`` the source was multiplied by, its ``color`` (rgba 0..1), ``source`` and
    whether it is rendered with ``smooth`` normals (scanned meshes) or flat (faceted primitives)."""

    key: str
    vertices: np.ndarray
    faces: np.ndarray
    scale: float = 1.0
    color: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    source: str = ""
    smooth: bool = False

    def __post_init__(self):
        object.__setattr__(self, "vertices", np.ascontiguousarray(self.vertices, "<f4").reshape(-1, 3))
        object.__setattr__(self, "faces", np.ascontiguousarray(self.faces, "<i4").reshape(-1, 3))


def attachment_name(key: str) -> str:
    """The MCAP attachment name of the mesh with content hash ``key``."""
    return ATTACHMENT_PREFIX + key


def encode_mesh(mesh: Mesh) -> bytes:
    """The attachment payload of ``mesh`` (see the module docstring)."""
    if not mesh.key:
        raise DataError("mesh: empty content hash")
    body = mesh.vertices.tobytes() + mesh.faces.tobytes()
    header = {"format": _FORMAT, "version": _VERSION, "units": "m", "mesh_hash": mesh.key,
              "hashed": "vertices" if mesh_digest(mesh.vertices, mesh.faces) == mesh.key else "source",
              "scale": float(mesh.scale), "vertices": len(mesh.vertices), "faces": len(mesh.faces),
              "color": [float(c) for c in mesh.color], "source": mesh.source, "smooth": bool(mesh.smooth),
              "compression": "zstd",
              "payload_sha256": hashlib.sha256(body).hexdigest()}
    head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(body)


def decode_mesh(data: bytes, key: str, where: str) -> Mesh:
    """The mesh in attachment payload ``data``, checked against its checksum and, where it can be
    recomputed, its content hash ``key``; a damaged payload is one :class:`DataError` naming ``where``."""
    bad = f"{where}: mesh attachment {key[:16]} is corrupt"
    if data[:len(MAGIC)] != MAGIC or len(data) < len(MAGIC) + 4:
        raise DataError(f"{bad} (not a {_FORMAT} payload)")
    (n,) = struct.unpack_from("<I", data, len(MAGIC))
    start = len(MAGIC) + 4
    try:
        header = json.loads(data[start:start + n])
        nv, nf = int(header["vertices"]), int(header["faces"])
        scale, color = float(header["scale"]), tuple(float(c) for c in header["color"])
        want, hashed, units = header["payload_sha256"], header["hashed"], header["units"]
    except (ValueError, KeyError, TypeError) as e:
        raise DataError(f"{bad} (header: {type(e).__name__}: {e})") from None
    if header.get("format") != _FORMAT or int(header.get("version", 0)) > _VERSION:
        raise DataError(f"{where}: mesh attachment {key[:16]} is {header.get('format')} v{header.get('version')}, "
                        f"this reader knows {_FORMAT} up to v{_VERSION}")
    if header.get("mesh_hash") != key:
        raise DataError(f"{bad} (its header names mesh {str(header.get('mesh_hash'))[:16]})")
    if units != "m" or not (scale > 0 and math.isfinite(scale)) or len(color) != 4:
        raise DataError(f"{bad} (units {units!r}, scale {scale}, colour {color})")
    try:
        body = zstandard.ZstdDecompressor().decompress(data[start + n:], max_output_size=(nv + nf) * 12)
    except zstandard.ZstdError as e:
        raise DataError(f"{bad} (zstd: {e})") from None
    if len(body) != (nv + nf) * 12 or hashlib.sha256(body).hexdigest() != want:
        raise DataError(f"{bad} (payload checksum mismatch)")
    vertices = np.frombuffer(body, "<f4", nv * 3).reshape(nv, 3)
    faces = np.frombuffer(body, "<i4", nf * 3, offset=nv * 12).reshape(nf, 3)
    if hashed == "vertices" and mesh_digest(vertices, faces) != key:
        raise DataError(f"{bad} (its content is not mesh {key[:16]})")
    if nf and (faces.min() < 0 or faces.max() >= nv):
        raise DataError(f"{bad} (a face names a vertex out of range)")
    if not np.isfinite(vertices).all():
        raise DataError(f"{bad} (a vertex is NaN or inf)")
    return Mesh(key, vertices, faces, scale, color, str(header.get("source", "")), bool(header.get("smooth", False)))
