"""Faults injected into real files, run through the real CLI: each is found (validate), refused or recovered
in one line, with the right exit code, and the inputs are byte-identical afterwards."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from mgdata.formats import iter_episodes, write_episodes
from mgdata.episode.records import EPISODE_SCHEMA, episodes_equal
from mgdata.episode.schema import CURRENT
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrShard

from helpers import REPO, cli, digest, sigkill, wait_for, write_log, write_shard

FIXTURES = REPO / "tests" / "fixtures" / "v1_0"
N, BLOCK, SIZE = 20, 8, 64  # three shard files per image array: samples [0, 8), [8, 16), [16, 20)


def one_line(proc: subprocess.CompletedProcess, code: int, pattern: str, stream: str = "stderr") -> str:
    """The single line the verb printed on ``stream`` (and nothing else there), matching ``pattern``."""
    text = getattr(proc, stream)
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    assert re.search(pattern, lines[0]), lines[0]
    return lines[0]


def invalid(path: Path, pattern: str) -> str:
    """validate of ``path`` says INVALID in one line matching ``pattern``, exit 1, stderr empty, input untouched."""
    before = digest(path)
    proc = cli("validate", path)
    line = one_line(proc, 1, pattern, "stdout")
    assert line.startswith(f"INVALID {path}") and not proc.stderr.strip()
    assert digest(path) == before
    return line


@pytest.fixture
def shard(tmp_path) -> Path:
    path = tmp_path / "a.zarr"
    write_shard(path, [synthetic_episode(i, seed=4, size=SIZE) for i in range(N)], size=SIZE, block=BLOCK)
    return path


def _edit(path: Path, name: str, values) -> None:
    """Overwrite the first values of one array, storing every chunk (zarr would drop an all-zero one)."""
    g = zarr.open_group(str(path), mode="r+", zarr_format=3)
    g[name].with_config({"write_empty_chunks": True})[:len(values)] = values


# --- validate finds the damage readers would otherwise take as data ------------------------------

def test_a_clean_shard_validates_and_carries_checksums(shard):
    proc = cli("validate", shard)
    line = one_line(proc, 0, rf"^ok {shard}: zarr, {N} episodes \(\d+ positive, \d+ negative\)$", "stdout")
    assert "checksum" not in line


def test_deleted_pre_rgb_chunk_folder(shard, tmp_path):
    shutil.rmtree(shard / "pre_rgb" / "c" / "1")
    invalid(shard, r"damaged: pre_rgb samples \[8, 16\) missing \(chunk file absent\)")
    before = digest(shard)
    proc = cli("convert", shard, tmp_path / "out.mcap")  # before: all-black episodes, written without a word
    one_line(proc, 2, r"pre_rgb samples \[8, 16\) are missing from the store")
    assert not list(tmp_path.glob("*out*")) and digest(shard) == before


def test_deleted_label_chunk(shard):
    (shard / "label" / "c" / "1").unlink()
    invalid(shard, r"damaged: label samples \[8, 16\) missing")


def test_flipped_byte_in_an_image(shard, tmp_path):
    f = shard / "post_rgb" / "c" / "1" / "0" / "0" / "0"
    data = bytearray(f.read_bytes())
    data[len(data) // 3] ^= 0x01
    f.write_bytes(bytes(data))
    invalid(shard, r"damaged: post_rgb samples \[8, 16\) cannot be decoded \(ValueError: Stored and computed "
                   r"checksum do not match")
    proc = cli("inspect", shard)
    one_line(proc, 2, r"post_rgb samples \[8, 16\) cannot be decoded .*the shard is damaged")


def test_an_older_shard_without_checksums_reads_and_says_so(tmp_path):
    old = tmp_path / "old.zarr"
    eps = write_shard(old, [synthetic_episode(i, size=32) for i in range(5)], size=32, checksums=False)
    proc = cli("validate", old)
    one_line(proc, 0, r"^ok .*: zarr, 5 episodes .*; no per-chunk checksums on pre_rgb, pre_mask, post_rgb, "
                      r"post_mask \(an older shard\)", "stdout")
    assert all(episodes_equal(a, b) for a, b in zip(eps, ZarrShard(old).iter_episodes(), strict=True))
    cli("convert", old, tmp_path / "new.zarr", check=0)
    assert "checksum" not in cli("validate", tmp_path / "new.zarr", check=0).stdout


def test_out_of_range_column(shard):
    _edit(shard, "u", np.array([500], np.int32))
    invalid(shard, r"1 bad rows: #0: column u is 500, outside the 64x64 image \(the episode says \d+\)")


def test_label_column_inverted_against_meta(shard):
    labels = ZarrShard(shard).labels()
    _edit(shard, "label", (1 - labels).astype(np.uint8))
    line = invalid(shard, rf"{N} bad rows: #0: column label is [01] but the episode's grasp.success is "
                          r"(true|false)")
    positives = int(labels.sum())
    assert f"({positives} positive" in line, "the counts come from the episodes, not the broken column"


def test_angle_index_inconsistent_with_angle(shard):
    index = ZarrShard(shard).column("angle_index").copy()
    g = zarr.open_group(str(shard), mode="r+", zarr_format=3)
    metas = list(g["meta"][:N])
    doc = json.loads(metas[2])
    doc["grasp"]["angle_index"] = (doc["grasp"]["angle_index"] + 3) % 16
    metas[2] = json.dumps(doc)
    g["meta"][:N] = np.array(metas, dtype=object)
    index[2] = doc["grasp"]["angle_index"]
    g["angle_index"][:N] = index
    invalid(shard, r"1 bad rows: #2: grasp.angle_index \d+ is not the bin of grasp.angle")


def test_truncated_shard_file(shard):
    f = shard / "pre_mask" / "c" / "0" / "0" / "0"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    invalid(shard, r"damaged: pre_mask samples \[0, 8\) cannot be decoded")


@pytest.mark.parametrize("where, pattern", [
    ("zarr.json", r"INVALID \S+: not a Zarr v3 group \("),
    ("pre_rgb/zarr.json", r"array 'pre_rgb' has unreadable metadata"),
])
def test_zarr_json_null(shard, where, pattern):
    (shard / where).write_text("null")
    invalid(shard, pattern)


def test_invalid_meta_json(shard):
    g = zarr.open_group(str(shard), mode="r+", zarr_format=3)
    metas = list(g["meta"][:N])
    metas[3] = metas[3][:40]
    g["meta"][:N] = np.array(metas, dtype=object)
    invalid(shard, r"1 bad rows: #3: meta is not valid JSON")


def test_random_bytes(tmp_path, shard):
    junk = tmp_path / "junk.zarr"
    junk.write_bytes(os.urandom(4096))
    invalid(junk, r"neither an MCAP file nor a Zarr store")
    (shard / "zarr.json").write_bytes(os.urandom(300))
    invalid(shard, r"not a Zarr v3 group")


def test_validate_lists_every_file_and_fails_if_one_is_bad(shard, tmp_path):
    good = tmp_path / "good.zarr"
    write_shard(good, [synthetic_episode(i, size=32) for i in range(3)], size=32)
    (shard / "zarr.json").write_text("null")
    proc = cli("validate", good, shard)
    assert proc.returncode == 1 and not proc.stderr.strip()
    lines = proc.stdout.splitlines()
    assert len(lines) == 2 and lines[0].startswith("ok ") and lines[1].startswith("INVALID ")


# --- augmented shards are validated as what they are --------------------------------------------

@pytest.fixture
def augmented(shard, tmp_path) -> Path:
    dst = tmp_path / "aug.zarr"
    cli("augment", shard, dst, "--block", "16", "--workers", "1", check=0)
    return dst


def test_augmented_shard_validates_ok(augmented):
    from mgdata.zarr import AugmentedShard

    n = len(AugmentedShard(augmented))
    one_line(cli("validate", augmented), 0, rf"^ok {augmented}: augmented zarr, {n} samples \(\d+ positive", "stdout")


def test_an_older_augmented_shard_reads_and_validates(shard, tmp_path, monkeypatch):
    """Before checksums, augment let zarr skip all-zero column chunks: there an absent chunk is zeros, not damage."""
    from mgdata.augment import materialize
    from mgdata.zarr import AugmentedShard
    from mgdata.zarr.store import CODECS

    monkeypatch.setattr("mgdata.augment.write.image_codecs", lambda name, codec: CODECS[codec])
    old = materialize([str(shard)], tmp_path / "old.zarr", block=16, workers=1, progress=False)
    for f in (old.path / Path("source_shard") / "c").iterdir():  # one source: the column is all zeros
        f.unlink()
    assert (AugmentedShard(old.path).column("source_shard") == 0).all()
    one_line(cli("validate", old.path), 0, r"^ok .*: augmented zarr, \d+ samples .*; no per-chunk checksums on "
                                           r"image, mask \(an older shard\)", "stdout")


def test_augmented_shard_damage_is_found(augmented):
    f = augmented / "image" / "c" / "1" / "0" / "0" / "0"
    data = bytearray(f.read_bytes())
    data[100] ^= 0x80
    f.write_bytes(bytes(data))
    _edit(augmented, "u", np.array([500.0]))
    invalid(augmented, r"damaged: image samples \[16, 32\) cannot be decoded .*; 1 bad rows: #0: column u is 500.0, "
                       r"is outside the 64x64 image")


# --- one output policy ---------------------------------------------------------------------------

def test_inspect_grid_refuses_an_existing_file_unless_force(shard, tmp_path):
    grid = tmp_path / "sheet.png"
    grid.write_bytes(b"keep me")
    before = digest(shard)
    proc = cli("inspect", shard, "--grid", grid, "-n", "4")
    one_line(proc, 2, r"sheet.png: already exists; pass --force to replace it")
    assert grid.read_bytes() == b"keep me" and not proc.stdout, "refused before any work"
    cli("inspect", shard, "--grid", grid, "-n", "4", "--force", check=0)
    assert grid.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.zarr", "sheet.png"], "no temporary left"
    folder = tmp_path / "sheets"
    folder.mkdir()
    one_line(cli("inspect", shard, "--grid", folder, "--force"), 2, r"sheets: is a folder, the output is a file")
    one_line(cli("inspect", shard, "--grid", tmp_path / "sheet.txt"), 2, r"sheet.txt: no image format")
    assert digest(shard) == before


def test_an_output_that_is_an_input_is_always_refused(shard, tmp_path):
    log = write_log(tmp_path / "a.mcap", [synthetic_episode(i, size=32) for i in range(3)])
    hashes = {p: digest(p) for p in (shard, log)}
    for args in (["convert", shard, shard, "--force"], ["convert", log, shard, log, "--force"],
                 ["convert", shard, shard / "inside.mcap"], ["migrate", log, "--out", log, "--force"],
                 ["augment", shard, shard], ["inspect", log, "--grid", log, "--force"]):
        one_line(cli(*args), 2, r"is the input .*; choose another output, the input is never overwritten")
    assert {p: digest(p) for p in hashes} == hashes


def test_convert_force_replaces_an_existing_output(shard, tmp_path):
    dst = tmp_path / "b.mcap"
    dst.write_bytes(b"old")
    one_line(cli("convert", shard, dst), 2, r"b.mcap: already exists; pass --force")
    assert dst.read_bytes() == b"old"
    cli("convert", shard, dst, "--force", check=0)
    assert len(list(iter_episodes(str(dst)))) == N
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.zarr", "b.mcap"]


def test_inspect_into_a_closed_pipe_is_quiet(shard):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout block-buffered, as in a shell
    cmd = [sys.executable, "-m", "metagrasp.cli", "inspect", str(shard)]
    proc = subprocess.run(f"{' '.join(cmd)} | head -1", shell=True, cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.stdout.startswith("episodes") and not proc.stderr.strip(), proc.stderr
    child = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    child.stdout.close()  # the reader is gone before the first write
    err = child.communicate(timeout=120)[1]
    assert child.returncode == 141 and "Traceback" not in err and "Exception ignored" not in err, err


# --- recovery paths that close -------------------------------------------------------------------

def test_a_truncated_v1_0_mcap_is_recovered_by_one_command(tmp_path):
    data = (FIXTURES / "episodes.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # two of the three episodes are complete
    before = digest(cut)
    one_line(cli("convert", cut, tmp_path / "x.zarr"), 2, r"run `metagrasp migrate .*cut.mcap --out NEW.mcap` first")
    one_line(cli("migrate", cut), 2, r"truncated MCAP .*`metagrasp migrate .*cut.mcap --out NEW.mcap`")
    fixed = tmp_path / "fixed.mcap"
    out = cli("migrate", cut, "--out", fixed, check=0).stdout
    now = re.escape(CURRENT[EPISODE_SCHEMA])  # migrated to the current version, whatever it is
    assert re.search(rf"recovered 2 complete episodes of .*cut.mcap into .*fixed.mcap \(v{now}\)", out), out
    assert digest(cut) == before and not (tmp_path / "x.zarr").exists()
    one_line(cli("validate", fixed), 0, r"^ok .*: mcap, 2 episodes", "stdout")
    fresh = [synthetic_episode(i, seed=7, size=32, shard="fixture-v1_0") for i in range(2)]
    assert all(episodes_equal(a, b) for a, b in zip(fresh, iter_episodes(str(fixed)), strict=True))


_SLOW_CONVERT = """
import sys, time
import mgdata.zarr.episodes as E
real = E.ZarrWriter.append
def slow(self, ep):
    time.sleep(0.01)
    return real(self, ep)
E.ZarrWriter.append = slow
from metagrasp.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_killed_convert_leaves_no_temporary_once_the_next_one_ran(tmp_path, python_child):
    src = write_log(tmp_path / "src.mcap", [synthetic_episode(i, size=32) for i in range(200)])
    before = digest(src)
    dst = tmp_path / "dst.zarr"
    child = python_child("-c", _SLOW_CONVERT, "convert", src, dst, stderr=subprocess.PIPE)
    temporaries = lambda: list(tmp_path.glob(".dst.tmp-*"))  # noqa: E731
    wait_for(child, lambda: any((t / "meta").exists() for t in temporaries()), timeout=60, what="the convert")
    assert sigkill(child) == -signal.SIGKILL
    assert temporaries() and not dst.exists(), "killed mid-write: a temporary named by its pid, no output"
    out = cli("convert", src, dst, check=0).stdout
    assert "wrote 200 episodes" in out
    assert not temporaries() and not list(tmp_path.glob("*partial*")), "the next run removed the dead one's"
    one_line(cli("validate", dst), 0, r"^ok .*: zarr, 200 episodes", "stdout")
    assert digest(src) == before


def test_merging_collections_whose_ids_overlap(tmp_path):
    a, b = tmp_path / "a.zarr", tmp_path / "b.mcap"
    write_episodes(str(a), [synthetic_episode(i, seed=1, size=32, shard="a") for i in range(5)])
    write_episodes(str(b), [synthetic_episode(i, seed=2, size=32, shard="b") for i in range(4)])
    hashes = {p: digest(p) for p in (a, b)}
    one_line(cli("convert", a, b, tmp_path / "all.zarr"), 2,
             r"b.mcap: episode id 0 is already used by an earlier input; pass --renumber")
    assert not list(tmp_path.glob("*all*")), "a refused merge leaves nothing"
    for out in ("all.zarr", "all.mcap"):
        proc = cli("convert", a, b, tmp_path / out, "--renumber", check=0)
        assert "b.mcap: ids +5" in proc.stdout
        one_line(cli("validate", tmp_path / out), 0, r"^ok .*, 9 episodes", "stdout")
        merged = list(iter_episodes(str(tmp_path / out)))
        assert [e.episode_id for e in merged] == list(range(9))
        assert [e.shard for e in merged] == ["a"] * 5 + ["b"] * 4, "each episode still names its source shard"
    assert ZarrShard(tmp_path / "all.zarr").attrs["renumbered"] == [{"source": str(b), "offset": 5, "episodes": 4}]
    from mgdata.mcap import mcap_summary

    meta = mcap_summary(tmp_path / "all.mcap")["metadata"]["metagrasp.convert"]
    assert json.loads(meta["renumbered"]) == [{"source": str(b), "offset": 5, "episodes": 4}]
    assert {p: digest(p) for p in hashes} == hashes
