"""The shared output machinery: atomic writes, the output policy, the folder lock."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from mgdata.files.atomic import atomic_path, remove_stale, temporary_name, write_json
from mgdata.errors import DataError
from mgdata.files.lock import LOCK_FILE, FolderLock, lock_owner
from mgdata.files.outputs import claim_output, same_path


def test_atomic_path_keeps_the_old_file_when_the_write_fails(tmp_path):
    target = tmp_path / "a.json"
    write_json(target, {"x": 1})
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert json.loads(target.read_text()) == {"x": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_atomic_path_keeps_the_extension_and_replaces_a_folder(tmp_path):
    assert temporary_name(tmp_path / "grid.png").suffix == ".png"
    (tmp_path / "store.zarr").mkdir()
    (tmp_path / "store.zarr" / "old").write_text("old")
    with atomic_path(tmp_path / "store.zarr") as tmp:
        tmp.mkdir()
        (tmp / "new").write_text("new")
    assert sorted(p.name for p in (tmp_path / "store.zarr").iterdir()) == ["new"]


def test_stale_temporaries_of_dead_writers_are_removed_live_ones_kept(tmp_path):
    target = tmp_path / "out.png"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait(timeout=30)
    stale = temporary_name(target, dead.pid)
    stale.write_text("left by a killed run")
    live = temporary_name(target, os.getppid())
    live.write_text("another writer, still running")
    other = temporary_name(tmp_path / "other.png", dead.pid)
    other.write_text("not ours")
    assert remove_stale(target) == [stale]
    assert live.exists() and other.exists() and not stale.exists()


def test_claim_output_refuses_an_input_and_an_existing_file(tmp_path):
    src = tmp_path / "in.mcap"
    src.write_bytes(b"data")
    with pytest.raises(DataError, match="is the input"):
        claim_output(src, [src], force=True)
    with pytest.raises(DataError, match="is the input"):
        claim_output(tmp_path / "sub" / ".." / "in.mcap", [str(src)], force=True)
    with pytest.raises(DataError, match="exists; pass --force"):
        claim_output(src)
    assert claim_output(src, force=True) == src
    assert src.read_bytes() == b"data"


def test_claim_output_refuses_an_output_inside_an_input_folder(tmp_path):
    (tmp_path / "collection").mkdir()
    with pytest.raises(DataError, match="is the input"):
        claim_output(tmp_path / "collection" / "x.rrd", [tmp_path / "collection"])


def test_claim_output_kind_and_parent(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "f").write_text("")
    with pytest.raises(DataError, match="is a folder"):
        claim_output(tmp_path / "d", force=True)
    with pytest.raises(DataError, match="is a file"):
        claim_output(tmp_path / "f", force=True, folder=True)
    with pytest.raises(DataError, match="is a file, so x.png cannot"):
        claim_output(tmp_path / "f" / "x.png")
    deep = claim_output(tmp_path / "new" / "deeper" / "x.png")
    assert deep.parent.is_dir()
    assert same_path(tmp_path / "new" / ".." / "f", tmp_path / "f")


def test_folder_lock_refuses_a_second_writer_and_names_the_first(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from mgdata.files.lock import FolderLock
        with FolderLock({str(tmp_path)!r}):
            print("locked", flush=True)
            time.sleep(60)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(DataError, match=rf"another writer holds this folder \(pid {holder.pid} on "):
            FolderLock(tmp_path).acquire()
    finally:
        holder.kill()
        holder.wait(timeout=30)
    # the killed holder's lock file stays, but the kernel released its lock: the next writer takes over
    assert (tmp_path / LOCK_FILE).exists()
    with FolderLock(tmp_path):
        assert lock_owner(tmp_path)["pid"] == os.getpid()
