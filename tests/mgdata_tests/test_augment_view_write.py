"""The augmented set: the lazy view's index, its materialization, and that both give the same items."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mgdata.augment import VARIANTS, augment
from mgdata.augment import (AUG_COLUMNS, AugmentedShard, AugmentedView, EpisodeTable, landing, materialize,
                              open_shard, shard_kind)
from mgdata.errors import DataError
from mgdata.episode.labels import LabelConfig, label_map
from mgdata.episode.records import TrainingSample
from mgdata.episode.schema import CURRENT, validate
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrShard, open_dataset

from helpers import sigkill, wait_for, write_shard

SIZE = 64
FAST = settings(max_examples=30, deadline=None)


def episode(i: int, reason: str | None = None, corner: bool = False):
    e = synthetic_episode(i, size=SIZE)
    if reason:
        e.grasp.reason = reason
    if corner:  # the one place a ±5° turn about the centre moves a grasp out of a 64² image
        e.grasp.u, e.grasp.v = 0, 0
    return e


def write(path, eps, block=8) -> list:
    return write_shard(path, eps, SIZE, block)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """Two shards: 13 episodes (two unconfirmed, one grasp in the corner) and 6 more."""
    root = tmp_path_factory.mktemp("src")
    a = write(root / "a.zarr", [episode(i, "unconfirmed" if i in (3, 9) else None, corner=i == 5) for i in range(13)])
    b = write(root / "b.zarr", [episode(i) for i in range(20, 26)])
    return [str(root / "a.zarr"), str(root / "b.zarr")], a + b


@pytest.fixture(scope="module")
def stored(source, tmp_path_factory):
    paths, _ = source
    dst = tmp_path_factory.mktemp("dst") / "aug.zarr"
    return materialize(paths, dst, block=16, workers=1, task_blocks=3, progress=False)


def same(a: TrainingSample, b: TrainingSample) -> bool:
    return (np.array_equal(a.rgb, b.rgb) and a.rgb.dtype == b.rgb.dtype and np.array_equal(a.mask, b.mask)
            and a.mask.dtype == b.mask.dtype and (a.u, a.v, a.angle, a.label) == (b.u, b.v, b.angle, b.label))


def test_training_labels_align_to_the_bin_grid():
    assert LabelConfig().align == "bin"
    s = synthetic_episode(1).sample()
    for flip, degrees in VARIANTS:
        out = augment(s, flip, degrees)
        lab = label_map(out.rgb, out.mask, out.u, out.v, out.angle, out.label)
        assert math.degrees(lab.residual) == pytest.approx(-degrees, abs=1e-9)  # the tilt the variant keeps


def test_index_is_22_per_trainable_sample_with_the_leftovers_counted(source):
    paths, eps = source
    view = AugmentedView(paths)
    trainable = [i for i, e in enumerate(eps) if e.trainable]
    assert view.untrainable == 2
    assert view.skipped == tuple((5, f, d) for f, d in VARIANTS if not accepts(eps[5].sample(), f, d))
    assert 0 < len(view.skipped) < 22
    assert len(view) == 22 * len(trainable) - len(view.skipped)
    pairs = [(i, v) for i in trainable for v in VARIANTS if (eps[i].episode_id, *v) not in view.skipped]
    assert [view.item(j) for j in range(len(view))] == [(i, *v) for i, v in pairs]
    first = [view.item(j) for j in range(22 * 4)]  # before the corner episode: j → (j // 22, j % 22) exactly
    assert first == [(trainable[j // 22], *VARIANTS[j % 22]) for j in range(22 * 4)]
    assert view.labels().tolist() == [eps[i].label for i, _ in pairs]
    assert view.object_ids() == [tuple(o.id for o in eps[i].objects) for i, _ in pairs]
    assert view.item(-1) == view.item(len(view) - 1)
    with pytest.raises(IndexError, match=f"augmented item {len(view)} is outside"):
        view[len(view)]


def accepts(sample: TrainingSample, flip: bool, degrees: float) -> bool:
    try:
        augment(sample, flip, degrees)
    except DataError:
        return False
    return True


@FAST
@given(j=st.integers(0, 10**6))
def test_a_view_item_is_augment_of_the_episodes_training_sample(source, j):
    paths, _ = source
    view = _view(tuple(paths))
    j %= len(view)
    i, flip, degrees = view.item(j)
    ep = open_dataset(paths).episode(i)
    assert same(view[j], augment(ep.sample(), flip, degrees))
    prov = view.provenance(j)
    validate("metagrasp.augmented_sample", prov)
    assert (prov["source_episode_id"], prov["flip"], prov["degrees"]) == (ep.episode_id, flip, float(degrees))
    assert prov["source_shard"] == ("a" if i < 13 else "b")


_VIEWS: dict = {}


def _view(paths: tuple) -> AugmentedView:
    return _VIEWS.setdefault(paths, AugmentedView(list(paths)))


@FAST
@given(u=st.integers(0, SIZE - 1), v=st.integers(0, SIZE - 1), k=st.integers(0, len(VARIANTS) - 1))
def test_the_index_agrees_with_augment_on_what_leaves_the_image(u, v, k):
    table = EpisodeTable((), (), np.array([0, 1]), (8,), SIZE, SIZE, np.zeros(1, np.int64), np.ones(1, np.uint8),
                         np.array([u], np.int32), np.array([v], np.int32), np.zeros(1), np.ones(1, bool), ((),))
    inside = bool(landing(table, VARIANTS)[0, k])
    s = TrainingSample(np.zeros((SIZE, SIZE, 3), np.uint8), np.zeros((SIZE, SIZE), bool), u, v, 0.0, 1)
    assert inside == accepts(s, *VARIANTS[k])


def test_materialized_items_are_bit_identical_to_the_view(source, stored):
    paths, _ = source
    view = _view(tuple(paths))
    assert len(stored) == len(view)
    for j in range(len(view)):
        assert same(stored.sample(j), view[j]), j
        assert stored.provenance(j) == view.provenance(j)
    np.testing.assert_array_equal(stored.column("variant"), view.variant)
    np.testing.assert_array_equal(stored.labels(), view.labels())
    assert stored.object_ids() == view.object_ids()
    block = stored.block(0, 16)
    assert block["image"].shape == (16, SIZE, SIZE, 3) and block["image"].dtype == np.uint8
    assert block["mask"].dtype == np.bool_ and stored.block_size == 16
    for name, dtype in AUG_COLUMNS.items():
        assert stored.column(name).dtype == np.dtype(dtype) and len(stored.column(name)) == len(view)


def test_the_store_describes_itself(source, stored):
    paths, eps = source
    attrs = stored.attrs
    validate("metagrasp.dataset", attrs)
    assert (attrs["kind"], attrs["count"], attrs["has_depth"]) == ("augmented", len(stored), False)
    assert (attrs["provenance_schema"], attrs["provenance_schema_version"]) == \
        ("metagrasp.augmented_sample", CURRENT["metagrasp.augmented_sample"])
    assert attrs["sources"] == [{"shard": "a", "path": paths[0], "count": 13},
                                {"shard": "b", "path": paths[1], "count": 6}]
    assert attrs["variants"] == [list(v) for v in VARIANTS]
    assert (attrs["untrainable"], attrs["source_samples"]) == (2, 17)
    assert attrs["skipped_outside"] == [list(s) for s in _view(tuple(paths)).skipped]
    assert set(attrs["arrays"]) == set(stored.fields)
    assert shard_kind(stored.path) == "augmented" and isinstance(open_shard(stored.path), AugmentedShard)
    assert isinstance(open_shard(paths[0]), ZarrShard)
    stored_bytes, raw = stored.nbytes()
    assert 0 < stored_bytes < raw
    assert not os.path.exists(stored.path + ".partial")


def test_worker_processes_write_the_same_store(source, stored, tmp_path):
    paths, _ = source
    other = materialize(paths, tmp_path / "w2.zarr", block=16, workers=2, task_blocks=2, progress=False)
    assert len(other) == len(stored)
    a, b = other.block(0, len(other)), stored.block(0, len(stored))
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.parametrize("exc", [DataError, KeyboardInterrupt])
def test_a_failed_write_leaves_nothing(source, tmp_path, monkeypatch, exc):
    paths, _ = source
    calls = {"n": 0}

    def failing(*args):
        calls["n"] += 1
        if calls["n"] > 100:
            raise exc("died mid-write")
        return augment(*args)

    monkeypatch.setattr("mgdata.augment.write.augment", failing)
    dst = tmp_path / "aug.zarr"
    with pytest.raises(exc, match="died mid-write"):
        materialize(paths, dst, block=16, workers=1, task_blocks=2, progress=False)
    assert not dst.exists() and not Path(str(dst) + ".partial").exists()


_CHILD = """
import sys, time
import mgdata.augment.write as A
real = A.augment
def slow(*a):
    time.sleep(0.003)
    return real(*a)
A.augment = slow
A.materialize(sys.argv[1:-1], sys.argv[-1], block=8, workers=1, progress=False)
"""


def test_a_killed_write_leaves_no_store_and_the_next_run_completes(source, tmp_path, python_child):
    paths, _ = source
    dst = tmp_path / "aug.zarr"
    partial = Path(str(dst) + ".partial")
    child = python_child("-c", _CHILD, *paths, dst, stderr=subprocess.PIPE)
    wait_for(child, (partial / "image" / "c").exists, timeout=30, what="the child writer")
    assert sigkill(child) == -signal.SIGKILL
    assert not dst.exists() and partial.exists()
    assert json.loads((partial / "zarr.json").read_text())["attributes"]["count"] == 0
    assert len(AugmentedShard(partial)) == 0  # uncommitted: reads as empty, never as a torn store …
    shard = materialize(paths, dst, block=8, workers=1, progress=False)  # … and the next run starts over
    assert len(shard) == len(_view(tuple(paths))) and not partial.exists()


def test_refusals(source, stored, tmp_path):
    paths, _ = source
    with pytest.raises(DataError, match="already exists"):
        materialize(paths, stored.path, workers=1, progress=False)
    with pytest.raises(DataError, match="local paths"):
        materialize(paths, "memory://x/aug.zarr", workers=1, progress=False)
    with pytest.raises(DataError, match="codec"):
        materialize(paths, tmp_path / "c.zarr", codec="png", workers=1, progress=False)
    foreign = tmp_path / "f.zarr.partial"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not an unfinished augmented shard"):
        materialize(paths, tmp_path / "f.zarr", workers=1, progress=False)
    assert (foreign / "notes.txt").exists()
    write(tmp_path / "u.zarr", [episode(i, "unconfirmed") for i in range(3)])
    with pytest.raises(DataError, match="no augmented samples"):
        materialize([str(tmp_path / "u.zarr")], tmp_path / "n.zarr", workers=1, progress=False)
    assert not (tmp_path / "n.zarr.partial").exists()
    for bad in ([], [(False,)], [("yes", 0)], [(False, 200)], [(False, 1), (False, 1.0)], [(True, math.nan)]):
        with pytest.raises(DataError, match="variants"):
            AugmentedView(paths, bad)
    with pytest.raises(DataError, match="kind is 'episodes'"):
        AugmentedShard(paths[0])
    with pytest.raises(DataError, match="AugmentedShard"):
        ZarrShard(stored.path)
    with pytest.raises(DataError, match="not a metagrasp shard"):
        shard_kind(tmp_path / "nowhere")


def test_custom_variants(source):
    paths, eps = source
    view = AugmentedView(paths, [(False, 0), (True, 2.5)])
    assert view.skipped == ((5, True, 2.5),) and len(view) == 2 * 17 - 1
    i, flip, degrees = view.item(3)
    assert (flip, degrees) == (True, 2.5)
    assert same(view[3], augment(open_dataset(paths).episode(i).sample(), True, 2.5))


def test_augment_verb(source, tmp_path, capsys):
    from metagrasp.cli import main

    paths, _ = source
    dst = tmp_path / "cli.zarr"
    assert main(["augment", *paths, str(dst), "--block", "8", "--workers", "1"]) == 0
    out = capsys.readouterr().out
    n = len(_view(tuple(paths)))
    assert f"wrote {n} samples (17 sources × 22 variants)" in out and "2 untrainable" in out
    assert f"{len(_view(tuple(paths)).skipped)} variants whose grasp would leave the image" in out
    assert AugmentedShard(dst).block_size == 8
    assert main(["augment", *paths, str(dst)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["augment", str(dst)]) == 2


def test_force_replaces_an_existing_output_only_once_the_new_one_is_complete(source, tmp_path):
    """``augment --force``: the old shard stays whole until the new one is written, then the two swap; an input is
    still refused."""
    from helpers import cli

    paths, _ = source
    dst = tmp_path / "aug.zarr"
    materialize(paths[:1], dst, block=8, workers=1, progress=False)
    first = len(AugmentedShard(dst))
    refused = cli("augment", *paths, str(dst), "--workers", "1", check=2)
    assert "pass --force" in refused.stderr and len(AugmentedShard(dst)) == first
    cli("augment", *paths, str(dst), "--workers", "1", "--force", check=0)
    assert len(AugmentedShard(dst)) == len(_view(tuple(paths))) > first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["aug.zarr"]  # nothing aside or partial left
    assert "is the input" in cli("augment", *paths, paths[0], "--force", check=2).stderr
