"""Recordings carry their meshes: each distinct mesh once per MCAP file, as an attachment keyed by its
content hash, read back with the ``mcap`` library and checked (mgdata.episode.meshes, McapWriter, read_meshes)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import struct
import warnings

import numpy as np
import pytest
from mcap.reader import make_reader

from mgdata.errors import DataError
from mgdata.mcap import McapReader, McapWriter, TruncatedMcapWarning, read_meshes
from mgdata.episode.meshes import MAGIC, MEDIA_TYPE, Mesh, attachment_name, decode_mesh, encode_mesh, mesh_digest
from mgdata.datasets.recording import ShardSink
from mgdata.episode.records import SceneObject
from mgdata.episode.synthetic import synthetic_episode
from mgdata.verbs.validate import validate_path

from helpers import cli
from test_mcap_time import assert_clean


def ring_mesh(scale: float = 1.0) -> Mesh:
    """A ring's vertices as a file would hold them (``scale`` to metres), its hash over the unscaled file."""
    a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    raw = np.concatenate([np.c_[r * np.cos(a), r * np.sin(a), np.full(24, z)] for r in (30, 40) for z in (0, 20)])
    faces = np.array([[i, (i + 1) % 24, 24 + i] for i in range(24)] * 4, np.int32) % len(raw)
    return Mesh(mesh_digest(raw, faces), raw * scale, faces, scale, (0.2, 0.4, 0.9, 1.0), "ring.obj", smooth=True)


def box_mesh() -> Mesh:
    v = np.array([[x, y, z] for x in (-.02, .02) for y in (-.03, .03) for z in (0, .04)], np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    return Mesh(mesh_digest(v, f), v, f, 1.0, (0.9, 0.3, 0.1, 1.0), "procedural:box")


def with_mesh(ep, *meshes: Mesh):
    """``ep`` showing one object per mesh (the first the aimed-at one)."""
    pose = ep.objects[0].pose
    return dataclasses.replace(ep, objects=[SceneObject(f"obj-{m.key[:6]}-{k}", "folder", m.key, m.scale, pose)
                                            for k, m in enumerate(meshes)])


def attachments(path) -> list:
    with open(path, "rb") as f:
        return list(make_reader(f).iter_attachments())


def test_payload_round_trip_and_what_it_checks():
    box, ring = box_mesh(), ring_mesh(0.001)
    for mesh in (box, ring):
        back = decode_mesh(encode_mesh(mesh), mesh.key, "x")
        assert np.array_equal(back.vertices, mesh.vertices) and np.array_equal(back.faces, mesh.faces)
        assert (back.scale, back.color, back.source, back.smooth) == (mesh.scale, mesh.color, mesh.source, mesh.smooth)
    # in millimetres the hash is over the file's own vertices: the scaled ones do not give it back
    assert mesh_digest(ring.vertices, ring.faces) != ring.key and b'"hashed":"source"' in encode_mesh(ring)
    assert b'"hashed":"vertices"' in encode_mesh(box)
    data = bytearray(encode_mesh(box))
    data[-5] ^= 0xFF
    with pytest.raises(DataError, match=rf"^x: mesh attachment {box.key[:16]} is corrupt \("):
        decode_mesh(bytes(data), box.key, "x")
    with pytest.raises(DataError, match="its header names mesh"):
        decode_mesh(encode_mesh(box), ring.key, "x")
    # a payload that is self-consistent but is not the mesh its name says: found by the content hash
    forged = encode_mesh(dataclasses.replace(box, vertices=box.vertices * 2))
    n = struct.unpack_from("<I", forged, len(MAGIC))[0]
    header = json.loads(forged[len(MAGIC) + 4:len(MAGIC) + 4 + n]) | {"hashed": "vertices"}
    head = json.dumps(header).encode()
    forged = MAGIC + struct.pack("<I", len(head)) + head + forged[len(MAGIC) + 4 + n:]
    with pytest.raises(DataError, match="its content is not mesh"):
        decode_mesh(forged, box.key, "x")


def test_each_mesh_is_attached_once_before_the_first_episode_that_needs_it(tmp_path):
    box, ring = box_mesh(), ring_mesh(0.001)
    eps = [with_mesh(synthetic_episode(0, size=32), box), with_mesh(synthetic_episode(1, size=32), box, ring),
           with_mesh(synthetic_episode(2, size=32), ring), with_mesh(synthetic_episode(3, size=32), box)]
    path = tmp_path / "run.mcap"
    with McapWriter(path, meshes={box.key: box, ring.key: ring}) as w:
        for ep in eps:
            w.write(ep)
    found = attachments(path)
    assert [a.name for a in found] == [attachment_name(box.key), attachment_name(ring.key)]
    assert {a.media_type for a in found} == {MEDIA_TYPE}
    with open(path, "rb") as f:  # file order: each attachment before the first chunk whose episode names it
        reader = make_reader(f)
        chunks = [ci.chunk_start_offset for ci in reader.get_summary().chunk_indexes]
        at = [ai.offset for ai in reader.get_summary().attachment_indexes]
        starts = [ci.message_start_time for ci in reader.get_summary().chunk_indexes]
    assert chunks[0] > at[0] and chunks[0] < at[1] < chunks[1]
    assert [a.log_time for a in found] == starts[:2]  # logged at the start of the episode that first shows it
    assert w.mesh_bytes == sum(len(a.data) for a in found)
    meshes = read_meshes(path)
    assert meshes.declared and set(meshes.meshes) == {box.key, ring.key}
    assert np.array_equal(meshes.meshes[ring.key].vertices, ring.vertices) and meshes.meshes[ring.key].scale == 0.001
    assert len(list(McapReader(path).episodes())) == 4
    assert_clean(path)  # rerun mcap check, the time model and validate stay clean with attachments
    assert "2 meshes attached" in cli("validate", path, check=0).stdout


def test_a_file_without_meshes_declares_none_and_a_missing_mesh_is_refused(tmp_path):
    old = tmp_path / "old.mcap"
    with McapWriter(old) as w:
        w.write(synthetic_episode(0, size=32))
    assert attachments(old) == [] and not read_meshes(old).declared and read_meshes(old).meshes == {}
    box = box_mesh()
    path = tmp_path / "new.mcap"
    with McapWriter(path, meshes={box.key: box}) as w:
        w.write(with_mesh(synthetic_episode(0, size=32), box))
        with pytest.raises(DataError, match="which the writer was not given"):
            w.write(with_mesh(synthetic_episode(1, size=32), ring_mesh()))
        assert w.written == 1
    assert [e.episode_id for e in McapReader(path).episodes()] == [0]


def test_a_cut_file_keeps_the_meshes_of_its_committed_episodes(tmp_path):
    box, ring = box_mesh(), ring_mesh()
    path = tmp_path / "cut.mcap"
    w = McapWriter(path, meshes={box.key: box, ring.key: ring})
    w.write(with_mesh(synthetic_episode(0, size=32), box))
    w.write(with_mesh(synthetic_episode(1, size=32), ring))
    cut = tmp_path / "cut2.mcap"
    cut.write_bytes(path.read_bytes())  # what a writer killed here leaves: write() ends its chunk on disk
    w.close()
    meshes = read_meshes(cut)  # no footer: found by scanning
    assert meshes.declared and set(meshes.meshes) == {box.key, ring.key}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedMcapWarning)
        assert len(list(McapReader(cut).episodes())) == 2


def test_every_collection_part_carries_the_meshes_of_its_own_episodes(tmp_path):
    box, ring = box_mesh(), ring_mesh(0.001)
    meshes = {box.key: box, ring.key: ring}
    first = [with_mesh(synthetic_episode(i, size=32), box) for i in range(2)]
    with ShardSink(tmp_path, 0, range(4), image_size=32, meshes=meshes) as sink:
        for ep in first:
            sink.write(ep)
    with ShardSink(tmp_path, 0, range(4), image_size=32, meshes=meshes) as sink:  # a second session: a new part
        for i in (2, 3):
            sink.write(with_mesh(synthetic_episode(i, size=32), ring, box))
        parts = sink.parts()
    assert len(parts) == 2
    assert [a.name for a in attachments(parts[0])] == [attachment_name(box.key)]
    assert [a.name for a in attachments(parts[1])] == [attachment_name(ring.key), attachment_name(box.key)]
    for part in parts:
        assert validate_path(str(part)).ok


def corrupt(path, old: bytes, new: bytes, keep_data_crc: bool = True) -> None:
    """Replace ``old`` by ``new`` (same length) once; without ``keep_data_crc`` the data section's crc is
    zeroed (MCAP: not checked), so only what the edit itself breaks is found."""
    data = bytearray(path.read_bytes())
    i = data.index(old)
    data[i:i + len(old)] = new
    if not keep_data_crc:
        end = data.rindex(b"\x0f" + (4).to_bytes(8, "little"))  # the DataEnd record: opcode, length, crc
        data[end + 9:end + 13] = bytes(4)
    path.write_bytes(bytes(data))


def recorded(tmp_path, name: str):
    box = box_mesh()
    path = tmp_path / name
    with McapWriter(path, meshes={box.key: box}) as w:
        for i in range(2):
            w.write(with_mesh(synthetic_episode(i, size=32), box))
    return path, box


def test_a_corrupt_attachment_is_one_clear_line(tmp_path):
    path, box = recorded(tmp_path, "bad.mcap")
    payload = encode_mesh(box)
    corrupt(path, payload[-12:], bytes(b ^ 0x55 for b in payload[-12:]))
    with pytest.raises(DataError, match=rf"^{path}: mesh attachment {box.key[:16]} is corrupt \("):
        read_meshes(path)
    line = cli("validate", path, check=1).stdout.strip()
    assert line.startswith(f"INVALID {path}: mesh attachment {box.key[:16]} is corrupt") and "\n" not in line


def test_a_missing_attachment_in_a_file_that_carries_its_meshes_is_invalid(tmp_path):
    path, box = recorded(tmp_path, "lost.mcap")
    corrupt(path, MEDIA_TYPE.encode(), MEDIA_TYPE[:-1].encode() + b"X", keep_data_crc=False)  # no longer a mesh
    assert read_meshes(path).meshes == {}
    line = cli("validate", path, check=1).stdout.strip()
    assert line.startswith(f"INVALID {path}: mcap, 2 episodes") and "2 objects name a mesh the file does not" in line
    assert box.key[:16] in line


def test_the_payload_checksum_is_sha256_of_what_is_drawn():
    box = box_mesh()
    data = encode_mesh(box)
    assert hashlib.sha256(box.vertices.tobytes() + box.faces.tobytes()).hexdigest().encode() in data


def test_migrate_carries_the_meshes_over(tmp_path):
    box, ring = box_mesh(), ring_mesh(0.001)
    path = tmp_path / "run.mcap"
    with McapWriter(path, meshes={box.key: box, ring.key: ring}) as w:
        w.write(with_mesh(synthetic_episode(0, size=32), box))
        w.write(with_mesh(synthetic_episode(1, size=32), ring))
    out = tmp_path / "migrated.mcap"
    cli("migrate", path, "--out", out, check=0)
    assert [a.name for a in attachments(out)] == [a.name for a in attachments(path)]
    assert set(read_meshes(out).meshes) == {box.key, ring.key}
    assert_clean(out)


def test_convert_carries_the_meshes_of_mcap_inputs_over_and_says_when_it_cannot(tmp_path):
    box, ring = box_mesh(), ring_mesh(0.001)
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    with McapWriter(first, meshes={box.key: box}) as w:
        w.write(with_mesh(synthetic_episode(0, size=32), box))
    with McapWriter(second, meshes={box.key: box, ring.key: ring}) as w:
        w.write(with_mesh(synthetic_episode(1, size=32), box, ring))
    merged = tmp_path / "merged.mcap"
    cli("convert", first, second, merged, check=0)
    carried = read_meshes(merged)
    assert carried.declared and set(carried.meshes) == {box.key, ring.key}
    assert sorted(a.name for a in attachments(merged)) == sorted(map(attachment_name, (box.key, ring.key)))
    assert np.array_equal(carried.meshes[ring.key].vertices, ring.vertices)
    line = cli("validate", merged, check=0).stdout
    assert line.startswith(f"ok {merged}: mcap, 2 episodes") and "2 meshes attached" in line
    assert_clean(merged)
    shard = tmp_path / "b.zarr"
    cli("convert", second, shard, check=0)
    mixed = tmp_path / "mixed.mcap"
    proc = cli("convert", first, shard, mixed, "--renumber", check=0)
    assert f"note: {shard} carries no meshes, so the output carries none" in proc.stderr
    assert attachments(mixed) == [] and not read_meshes(mixed).declared
    assert cli("validate", mixed, check=0).stdout.startswith(f"ok {mixed}")
