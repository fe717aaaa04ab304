"""The MCAP time model (docs/DESIGN.md §4): each episode owns an interval of the file's timeline.

Judged by Rerun's own checker, ``rerun mcap check`` / ``rerun mcap info`` (the ``rerun`` command
that rerun-sdk installs beside this interpreter), on files written by the writer, by ``convert``
and by the collector, and against a file from before the model (the frozen v1.0 fixture), where
the checker must find the fault, so these tests can fail.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from mgdata.mcap import EPISODE_TOPIC, McapReader, McapWriter
from mgdata.mcap.writer import EPISODE_GAP_NS
from mgdata.episode.records import episodes_equal
from mgdata.episode.synthetic import synthetic_episode

from helpers import REPO, cli, write_log, write_shard

RERUN = Path(sys.executable).with_name("rerun")
FIXTURE = REPO / "tests" / "fixtures" / "v1_0" / "episodes.mcap"
#: One row of ``rerun mcap check``'s table: status, channel id, chunks, topic, issues.
ROW = re.compile(r"^(ok|PROBLEM|\S+)\s+(\d+)\s+(\d+)\s+(/\S+)\s+(.*)$")


def rerun(*args: str | Path) -> str:
    assert RERUN.is_file(), f"no {RERUN}: rerun-sdk, a dependency, installs it"
    proc = subprocess.run([str(RERUN), *map(str, args)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def check(path: Path) -> dict[str, tuple[str, int, str]]:
    """``rerun mcap check``'s verdict per topic: (status, chunks, issues)."""
    out = rerun("mcap", "check", path)
    rows = {m[4]: (m[1], int(m[3]), m[5]) for m in map(ROW.match, out.splitlines()) if m}
    assert rows, out  # the table is there: a changed format must fail here, not pass silently
    return rows


def assert_clean(path: Path) -> None:
    rows = check(path)
    assert all(status == "ok" for status, _, _ in rows.values()), rows
    assert EPISODE_TOPIC in rows and "/tf" in rows
    info = rerun("mcap", "info", path)
    assert re.search(r"^\s*Overlapping time ranges\s+no$", info, re.M), info
    reader = McapReader(path)
    list(reader.episodes())
    assert reader.time_order.ok, reader.time_order
    proc = cli("validate", path, check=0)
    assert proc.stdout.startswith("ok ") and "out of order" not in proc.stdout, proc.stdout


def collection_like(n: int = 8, mixed_depth: bool = True) -> list:
    """Episodes as a collector logs them: stamped at their wall-clock start, closer together than their
    simulated trajectories last (here 1 ns apart, 190 ms each); some or all with depth."""
    return [synthetic_episode(i, size=32, depth=i % 3 == 0 or not mixed_depth, traj_len=20) for i in range(n)]


def _stamps(msg) -> set[int]:
    """A Foxglove message's own timestamps (an annotation's are on its shapes)."""
    holders = [*msg.points, *msg.circles] if msg.DESCRIPTOR.name == "ImageAnnotations" else [msg]
    return {h.timestamp.seconds * 1_000_000_000 + h.timestamp.nanos for h in holders}


def test_each_episode_owns_an_interval_in_file_order(tmp_path):
    episodes = collection_like(5)
    path = write_log(tmp_path / "run.mcap", episodes)
    with open(path, "rb") as f:
        every = [(c.topic, m.log_time, m.publish_time)
                 for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = sorted({topic for topic, _, _ in every} - {EPISODE_TOPIC})
        rows = [(c.topic, m.log_time, m.publish_time, d)
                for _, c, m, d in reader.iter_decoded_messages(topics, log_time_order=False)]
    ends = [log for topic, log, _ in every if topic == EPISODE_TOPIC]
    assert all(log == pub for _, log, pub in every)
    assert all(_stamps(d) == {log} for _, log, _, d in rows)  # the Foxglove timestamps say the same
    logs = [log for _, log, _ in every]
    assert logs == sorted(logs)  # file order is time order
    start = episodes[0].stamp_ns
    for ep, end in zip(episodes, ends, strict=True):
        assert end == start + int(ep.trajectory.t_ns[-1])
        start = max(ep.stamp_ns, end + EPISODE_GAP_NS)
    first = [log for topic, log, _, _ in rows if topic == "/pre/rgb"]
    post = [log for topic, log, _, _ in rows if topic == "/post/rgb"]
    assert first[0] == episodes[0].stamp_ns and post == ends  # pre images at the start, post at the end
    got = list(McapReader(path))
    assert all(episodes_equal(a, b) for a, b in zip(got, episodes, strict=True))


def test_stamps_later_than_the_interval_keep_the_wall_clock(tmp_path):
    episodes = collection_like(3)
    for k, ep in enumerate(episodes):
        ep.stamp_ns = 10**18 + k * 10 * 10**9  # ten seconds apart: more than a trajectory lasts
    path = write_log(tmp_path / "run.mcap", episodes)
    with open(path, "rb") as f:
        starts = [m.log_time for _, c, m in make_reader(f).iter_messages(topics=["/pre/rgb"], log_time_order=False)]
    assert starts == [ep.stamp_ns for ep in episodes]
    assert_clean(path)


def test_collection_like_file_passes_rerun_check(tmp_path):
    episodes = collection_like()
    path = write_log(tmp_path / "run.mcap", episodes)
    assert_clean(path)
    assert check(path)["/tf"][1] == len(episodes)  # one chunk per episode, each clean
    png = write_log(tmp_path / "png.mcap", episodes, image_encoding="png")
    assert_clean(png)


def test_converted_files_pass_rerun_check(tmp_path):
    episodes = collection_like(mixed_depth=False)  # a shard holds depth for all or none
    shard = tmp_path / "a.zarr"
    write_shard(shard, episodes, size=32, has_depth=True)
    cli("convert", shard, tmp_path / "from-zarr.mcap", check=0)
    assert_clean(tmp_path / "from-zarr.mcap")
    cli("convert", tmp_path / "from-zarr.mcap", tmp_path / "again.mcap", check=0)
    assert_clean(tmp_path / "again.mcap")
    for name in ("from-zarr.mcap", "again.mcap"):
        got = list(McapReader(tmp_path / name))
        assert all(episodes_equal(a, b) for a, b in zip(got, episodes, strict=True)), name


def test_an_older_file_is_found_out_read_and_converted(tmp_path):
    """The frozen v1.0 fixture was written before the time model: Rerun's checker and validate both say so,
    it still reads, and migrate (as every v1.0 file needs) or convert puts it on the model."""
    old = tmp_path / "old.mcap"
    shutil.copyfile(FIXTURE, old)
    rows = check(old)
    status, chunks, issues = rows["/tf"]
    assert status == "PROBLEM" and "unordered chunks on message_log_time" in issues, rows
    assert re.search(r"^\s*Overlapping time ranges\s+yes$", rerun("mcap", "info", old), re.M)
    unordered = int(re.match(r"(\d+) unordered chunks on message_log_time", issues)[1])
    assert unordered > 0
    migrated = tmp_path / "migrated.mcap"
    cli("migrate", old, "--out", migrated, check=0)  # re-timed onto the model, payloads copied byte for byte
    assert_clean(migrated)
    fresh = tmp_path / "fresh.mcap"
    cli("convert", migrated, fresh, check=0)
    assert_clean(fresh)
    expected = [synthetic_episode(i, seed=7, size=32, shard="fixture-v1_0") for i in range(3)]
    for path in (migrated, fresh):
        got = list(McapReader(path))
        assert all(episodes_equal(a, b) for a, b in zip(got, expected, strict=True)), path


def test_a_cut_file_keeps_the_model_up_to_the_cut(tmp_path):
    path = write_log(tmp_path / "run.mcap", collection_like(4))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    reader = McapReader(cut)
    with pytest.warns(UserWarning, match="truncated"):
        n = sum(1 for _ in reader.episodes())
    assert 0 < n < 4 and reader.time_order.ok


def test_the_writer_continues_the_timeline_after_a_failed_write(tmp_path):
    episodes = collection_like(3)
    bad = synthetic_episode(9, size=32)
    bad.trajectory.pose[0, 0] = float("nan")  # its record cannot be JSON: refused before anything is written
    path = tmp_path / "run.mcap"
    with McapWriter(path) as w:
        w.write(episodes[0])
        with pytest.raises(ValueError):
            w.write(bad)
        for ep in episodes[1:]:
            w.write(ep)
    assert_clean(path)
    got = list(McapReader(path))
    assert all(episodes_equal(a, b) for a, b in zip(got, episodes, strict=True))


@pytest.mark.sim
def test_a_collection_folder_passes_rerun_check(tmp_path):
    pytest.importorskip("sapien")
    out = tmp_path / "data"
    cli("collect", "--objects", "train", "--samples", 4, "--workers", 1, "--out", out, check=0)
    parts = sorted(out.glob("*.mcap"))
    assert parts
    for part in parts:
        assert_clean(part)
