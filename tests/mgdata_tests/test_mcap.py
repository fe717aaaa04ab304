"""MCAP episode logs: bit-exact round trips, crash and truncation recovery, refusals, Rerun import."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import SeekingReader, make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from mgdata.errors import DataError, VersionError
from mgdata.mcap import IMAGE_TOPICS, McapReader, McapWriter, TruncatedMcapWarning, mcap_summary, read_mcap
from mgdata.mcap.writer import _quat_xyzw
from mgdata.episode.records import Episode, episodes_equal
from mgdata.episode.synthetic import synthetic_episode

from helpers import sigkill, write_log


def _read_recording(path: Path) -> tuple[list[Episode], list[warnings.WarningMessage]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        episodes = list(read_mcap(path))
    return episodes, caught


def _assert_same(got: list[Episode], want: list[Episode]) -> None:
    assert len(got) == len(want)
    for i, (a, b) in enumerate(zip(got, want)):
        assert episodes_equal(a, b), f"episode {i} differs after the round trip"


@pytest.mark.parametrize("encoding,depth,size", [("raw", False, 224), ("png", False, 64), ("raw", True, 64),
                                                 ("png", True, 64)])
def test_round_trip_is_bit_exact(tmp_path, encoding, depth, size):
    episodes = [synthetic_episode(i, seed=3, size=size, depth=depth) for i in range(4)]
    path = write_log(tmp_path / "run.mcap", episodes, image_encoding=encoding)
    got, caught = _read_recording(path)
    _assert_same(got, episodes)
    assert not caught, [str(w.message) for w in caught]
    info = mcap_summary(path)
    assert info["episodes"] == 4 and info["truncated"] is False
    want_schema = "foxglove.CompressedImage" if encoding == "png" else "foxglove.RawImage"
    for field in ("pre_rgb", "pre_mask", "post_rgb", "post_mask"):
        assert info["topics"][IMAGE_TOPICS[field]] == {"schema": want_schema, "message_encoding": "protobuf",
                                                       "messages": 4}
    assert ("/pre/depth" in info["topics"]) == depth
    assert info["topics"]["/tf"]["schema"] == "foxglove.FrameTransform"
    assert info["topics"]["/episode"]["schema"] == "metagrasp.grasp_episode"
    assert McapReader(path).count() == 4


def test_file_layout_chunk_per_episode_with_crcs(tmp_path):
    path = write_log(tmp_path / "run.mcap", [synthetic_episode(i, size=32) for i in range(3)])
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    assert summary.statistics.chunk_count == 3
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert all(c.uncompressed_crc != 0 for c in chunks)


def test_generic_reader_decodes_the_foxglove_messages(tmp_path):
    ep = synthetic_episode(0, size=32)
    path = write_log(tmp_path / "run.mcap", [ep])
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = ["/pre/rgb", "/pre/mask", "/pre/annotations"]
        decoded = {c.topic: m for _, c, _, m in reader.iter_decoded_messages(topics, log_time_order=False)}
    mask = decoded["/pre/mask"]
    assert (mask.encoding, mask.width, mask.height, mask.step) == ("mono8", 32, 32, 32)
    assert set(mask.data) == {0, 255}  # viewers show 0/1 masks as black
    assert mask.data == bytes(ep.pre_mask.astype(np.uint8).ravel() * 255)
    assert decoded["/pre/rgb"].encoding == "rgb8" and decoded["/pre/rgb"].data == ep.pre_rgb.tobytes()
    assert decoded["/pre/annotations"].circles[0].position.x == ep.grasp.u


def test_reads_in_file_order_not_log_time_order(tmp_path):
    episodes = [synthetic_episode(i, size=32) for i in range(4)]
    for k, ep in enumerate(episodes):
        ep.stamp_ns = 10**18 - k * 10**9  # each episode logged before the one written ahead of it
    got, _ = _read_recording(write_log(tmp_path / "run.mcap", episodes))
    assert [e.episode_id for e in got] == [0, 1, 2, 3]
    _assert_same(got, episodes)


def test_each_write_is_on_disk_before_close(tmp_path):
    path = tmp_path / "open.mcap"
    episodes = [synthetic_episode(i, size=32, depth=True) for i in range(3)]
    w = McapWriter(path)
    for k, ep in enumerate(episodes, 1):
        w.write(ep)
        got, caught = _read_recording(path)
        _assert_same(got, episodes[:k])
        assert [type(c.message) for c in caught] == [TruncatedMcapWarning]
    w.close()
    got, caught = _read_recording(path)
    _assert_same(got, episodes)
    assert not caught


def _chunk_ends(path: Path) -> list[int]:
    with open(path, "rb") as f:
        return [c.chunk_start_offset + c.chunk_length for c in SeekingReader(f).get_summary().chunk_indexes]


def test_truncated_file_yields_the_complete_prefix_and_one_warning(tmp_path):
    episodes = [synthetic_episode(i, size=24, depth=i % 2 == 1, traj_len=3) for i in range(5)]
    full = write_log(tmp_path / "full.mcap", episodes)
    data = full.read_bytes()
    ends = _chunk_ends(full)  # an episode is committed once its chunk is complete
    cuts = {0, 5, 8, 30, ends[0] - 1, ends[0], ends[0] + 1, (ends[1] + ends[2]) // 2, ends[2], ends[3] + 7,
            ends[4], ends[4] + 40, len(data) - 100, len(data) - 4, len(data) - 1}
    for cut in sorted(cuts):
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        n = sum(end <= cut for end in ends)
        reader = McapReader(path)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            got = list(reader.episodes())
        _assert_same(got, episodes[:n])
        assert reader.truncated is True, cut
        assert len(caught) == 1 and caught[0].category is TruncatedMcapWarning, (cut, caught)
        text = str(caught[0].message)
        assert "truncated" in text and f"recovered {n} complete episodes" in text and "\n" not in text
        info = mcap_summary(path)
        assert (info["episodes"], info["truncated"]) == (n, True), cut


def test_damaged_chunk_is_an_error_not_a_silent_cut(tmp_path):
    path = write_log(tmp_path / "run.mcap", [synthetic_episode(i, size=32) for i in range(3)])
    data = bytearray(path.read_bytes())
    middle = (_chunk_ends(path)[0] + _chunk_ends(path)[1]) // 2
    data[middle] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match="damaged"):
        list(read_mcap(path))


@pytest.mark.parametrize("content", [b"hello, this is not a log\n" * 20, b"\x89PNG\r\n\x1a\n" + bytes(100), b"{}"])
def test_garbage_file_is_refused_in_one_line(tmp_path, content):
    path = tmp_path / "junk.mcap"
    path.write_bytes(content)
    for call in (read_mcap, McapReader, mcap_summary):
        with pytest.raises(DataError, match="is not an MCAP file") as err:
            call(path)
        assert "\n" not in str(err.value)


def test_missing_file_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        read_mcap(tmp_path / "absent.mcap")


@pytest.mark.parametrize("change,error,message", [
    ({"schema_version": "2.0"}, VersionError, "newer"),
    ({"schema_version": "1.9"}, VersionError, "newer"),
    ({"schema_version": "1.0"}, VersionError, "migrate"),
    ({"schema": "metagrasp.dataset"}, DataError, "expected 'metagrasp.grasp_episode'"),
])
def test_foreign_or_newer_episode_record_is_refused(tmp_path, monkeypatch, change, error, message):
    honest = Episode.meta
    monkeypatch.setattr(Episode, "meta", lambda self: {**honest(self), **change})
    path = write_log(tmp_path / "run.mcap", [synthetic_episode(0, size=16)])
    monkeypatch.setattr(Episode, "meta", honest)
    with pytest.raises(error, match=message) as err:
        list(read_mcap(path))
    assert "episode #0" in str(err.value)


def test_bad_writer_options_are_refused(tmp_path):
    with pytest.raises(DataError, match="image_encoding"):
        McapWriter(tmp_path / "a.mcap", image_encoding="jpeg")
    with pytest.raises(DataError, match="compression"):
        McapWriter(tmp_path / "b.mcap", compression="gzip")


_CHILD = """
import sys
from mgdata.mcap import McapWriter
from mgdata.episode.synthetic import synthetic_episode
with McapWriter(sys.argv[1]) as w:
    i = 0
    while True:
        w.write(synthetic_episode(i, size=96, depth=i % 3 == 0))
        print(i, flush=True)
        i += 1
"""


def test_sigkill_mid_stream_loses_at_most_the_episode_in_flight(tmp_path, python_child):
    path = tmp_path / "killed.mcap"
    proc = python_child("-c", _CHILD, path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    done = -1
    while done < 20:
        line = proc.stdout.readline()
        assert line, f"writer died early: {proc.stderr.read()[-2000:]}"
        done = int(line)
    assert sigkill(proc, timeout=10) == -signal.SIGKILL
    reader = McapReader(path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = list(reader.episodes())
    assert reader.truncated is True
    assert len(got) >= done + 1, f"only {len(got)} episodes back, {done + 1} were written before the kill"
    _assert_same(got, [synthetic_episode(i, size=96, depth=i % 3 == 0) for i in range(len(got))])
    assert [c.category for c in caught] == [TruncatedMcapWarning]
    assert f"recovered {len(got)} complete episodes" in str(caught[0].message)


def test_rotation_to_quaternion_matches_scipy():
    from scipy.spatial.transform import Rotation

    rotations = list(Rotation.random(200, random_state=7)) + [Rotation.from_rotvec([np.pi, 0, 0]),
                                                                Rotation.from_rotvec([0, np.pi, 0]),
                                                                Rotation.from_rotvec([0, 0, np.pi]),
                                                                Rotation.identity()]
    for r in rotations:
        q, want = np.array(_quat_xyzw(r.as_matrix())), r.as_quat()
        assert min(np.abs(q - want).max(), np.abs(q + want).max()) < 1e-12


def _rerun_binary() -> str | None:
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.exists() else shutil.which("rerun")


@pytest.mark.parametrize("encoding,component", [("raw", "Image:buffer"), ("png", "EncodedImage:blob")])
def test_rerun_converts_the_file_headless(tmp_path, encoding, component):
    src = write_log(tmp_path / "run.mcap", [synthetic_episode(i, size=32, depth=True) for i in range(2)],
                    image_encoding=encoding)
    rrd = tmp_path / "run.rrd"
    rerun = _rerun_binary()
    assert rerun, "no `rerun` CLI: it comes with rerun-sdk, a hard dependency"
    subprocess.run([rerun, "mcap", "convert", str(src), "-o", str(rrd)], check=True, capture_output=True, timeout=120)
    assert rrd.stat().st_size > 0
    listing = subprocess.run([rerun, "rrd", "print", "-v", str(rrd)], check=True, capture_output=True, text=True,
                             timeout=120).stdout
    for topic in ("/pre/rgb", "/pre/mask", "/post/rgb", "/post/mask"):
        assert f"{topic}@{component}" in listing, f"{topic} is not an image entity in the .rrd"
    assert "/pre/depth@Image:buffer" in listing
    assert "/tf@Transform3D:translation" in listing
