"""The torch loader: items = label maps of the right samples, each exactly once an epoch, balanced
batches, object-level splits, pickling without open stores."""

from __future__ import annotations

import collections
import pickle
import subprocess
import sys
import uuid
from multiprocessing.reduction import ForkingPickler

import fsspec
import numpy as np
import pytest
import torch
import torch.multiprocessing  # noqa: F401  (registers the tensor reductions with ForkingPickler)
from hypothesis import given, settings, strategies as st
from torch.utils.data import DataLoader

from mgdata.augment import VARIANTS, augment
from mgdata.augment import AugmentedView, materialize
from mgdata.errors import DataError
from mgdata.episode.labels import LabelConfig, label_map
from mgdata.episode.synthetic import synthetic_episode
from mgdata.datasets.splits import object_mask, split_by_object
from mgmodel.loader import GraspDataset, Packed, expand
from mgdata.zarr import open_dataset

from helpers import write_shard

SIZE = 64
FAST = settings(max_examples=12, deadline=None)


def write(path, ids, block=8, unconfirmed=(), positives=None) -> list:
    eps = []
    for i in ids:
        e = synthetic_episode(i, size=SIZE)
        if i in unconfirmed:
            e.grasp.reason = "unconfirmed"
        if positives is not None:
            e.grasp.success = i in positives
        eps.append(e)
    return write_shard(path, eps, SIZE, block)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    a, b = str(root / "a.zarr"), str(root / "b.zarr")
    eps = write(a, range(11), unconfirmed=(4,)) + write(b, range(30, 36))
    aug = str(root / "aug.zarr")
    materialize([a, b], aug, block=16, workers=1, progress=False)
    return {"paths": [a, b], "eps": eps, "aug": aug, "view": AugmentedView([a, b])}


def items(ds, workers=0) -> list[dict]:
    out = []
    for x in DataLoader(ds, batch_size=None, num_workers=workers):
        if x["image"].dim() == 4:
            out += [{k: v[b] for k, v in x.items()} for b in range(len(x["label"]))]
        else:
            out.append(x)
    return out


def expected(sample, cfg=LabelConfig()) -> dict:
    lab = label_map(sample.rgb, sample.mask, sample.u, sample.v, sample.angle, sample.label, cfg)
    return {"image": lab.image.transpose(2, 0, 1).astype(np.float32) / np.float32(255), "cls": lab.cls.astype(np.int64),
            "weight": lab.weight, "centre": lab.centre, "residual": lab.residual, "clipped": lab.clipped,
            "angle": sample.angle, "label": sample.label}


def check(item: dict, want: dict) -> None:
    np.testing.assert_array_equal(item["image"].numpy(), want["image"])
    assert item["image"].dtype == torch.float32 and 0 <= item["image"].min() and item["image"].max() <= 1
    np.testing.assert_array_equal(item["cls"].numpy(), want["cls"])
    assert item["cls"].dtype == torch.int64 and item["weight"].dtype == torch.float32
    np.testing.assert_array_equal(item["weight"].numpy(), want["weight"])
    assert tuple(item["centre"].tolist()) == want["centre"] and int(item["clipped"]) == want["clipped"]
    assert float(item["residual"]) == want["residual"] and float(item["angle"]) == want["angle"]
    assert int(item["label"]) == want["label"]


def test_importing_the_data_modules_loads_no_torch():
    code = ("import sys, mgdata.datasets.sampler, mgdata.datasets.splits, mgdata.augment, mgdata.verbs.cli; "
            "assert 'torch' not in sys.modules, 'torch'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_lazy_items_are_the_label_maps_of_the_view_and_of_the_store(data):
    view = data["view"]
    lazy = {int(x["index"]): x for x in items(GraspDataset(data["paths"], augment="all", seed=3))}
    stored = {int(x["index"]): x for x in items(GraspDataset(data["aug"], batch_size=5), workers=2)}
    assert sorted(lazy) == sorted(stored) == list(range(len(view))) and len(view) == 22 * 16
    for j in range(len(view)):
        i, flip, degrees = view.item(j)
        check(lazy[j], expected(view[j]))
        for name in lazy[j]:
            assert torch.equal(lazy[j][name], stored[j][name]), (j, name)
        assert (int(lazy[j]["episode_id"]), bool(lazy[j]["flip"]), float(lazy[j]["degrees"])) == \
            (view.table.episode_id[i], flip, degrees)
        assert float(lazy[j]["residual"]) == pytest.approx(-np.radians(degrees), abs=1e-12)  # align="bin"


def test_episode_items_are_the_label_maps_of_the_training_samples(data):
    ds = open_dataset(data["paths"])
    got = items(GraspDataset(data["paths"], batch_size=4), workers=2)
    assert sorted(int(x["index"]) for x in got) == [i for i in range(len(ds)) if i != 4]
    for x in got:
        ep = ds.episode(int(x["index"]))
        check(x, expected(ep.sample()))
        assert (int(x["episode_id"]), bool(x["flip"]), float(x["degrees"])) == (ep.episode_id, False, 0.0)


def test_random_augmentation_draws_one_variant_per_sample_and_epoch(data):
    ds = GraspDataset(data["paths"], augment=True, seed=1)
    source = open_dataset(data["paths"])
    seen = set()
    for epoch in range(3):
        ds.set_epoch(epoch)
        got = items(ds)
        assert sorted(int(x["index"]) for x in got) == [i for i in range(len(source)) if i != 4]
        for x in got[:6]:
            flip, degrees = bool(x["flip"]), float(x["degrees"])
            assert (flip, degrees) in VARIANTS
            check(x, expected(augment(source.episode(int(x["index"])).sample(), flip, degrees)))
        seen |= {(int(x["index"]), bool(x["flip"]), float(x["degrees"])) for x in got}
    assert len(seen) > 16 * 2  # new draws each epoch
    ds.set_epoch(7)
    a = [(int(x["index"]), float(x["degrees"])) for x in items(ds)]
    assert a == [(int(x["index"]), float(x["degrees"])) for x in items(ds)]  # the same epoch twice: same order


def indices(batch: dict) -> list[int]:
    return [int(j) for j in batch["index"].reshape(-1)]


@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("kind", ["episodes", "all", "augmented"])
def test_every_sample_exactly_once_per_epoch(data, kind, workers):
    paths = data["aug"] if kind == "augmented" else data["paths"]
    n = len(data["view"]) if kind != "episodes" else 16
    for batch_size, n_epochs in ((None, 1), (7, 2)):
        ds = GraspDataset(paths, augment="all" if kind == "all" else False, batch_size=batch_size, buffer_blocks=2)
        loader = DataLoader(ds, batch_size=None, num_workers=workers, persistent_workers=workers > 0)
        epochs = [[j for x in loader for j in indices(x)] for _ in range(n_epochs)]
        for got in epochs:
            counts = collections.Counter(got)
            assert len(got) == n and len(counts) == n and max(counts.values()) == 1
        assert n_epochs == 1 or epochs[0] != epochs[1]  # a new order each epoch, persistent workers too
    assert len(GraspDataset(paths, augment="all" if kind == "all" else False)) == n


@FAST
@given(buffer_blocks=st.integers(1, 5), batch_size=st.one_of(st.none(), st.integers(1, 40)),
       shuffle=st.booleans(), seed=st.integers(0, 2**32), mode=st.sampled_from([False, "random", "all"]))
def test_any_configuration_covers_the_epoch_once(data, buffer_blocks, batch_size, shuffle, seed, mode):
    ds = GraspDataset(data["paths"], augment=mode, buffer_blocks=buffer_blocks, batch_size=batch_size,
                      shuffle=shuffle, seed=seed)
    got = [int(x["index"]) for x in items(ds)]
    want = list(range(len(data["view"]))) if mode == "all" else [i for i in range(17) if i != 4]
    assert sorted(got) == want
    if not shuffle:
        assert got == want


@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("positives", [0.5, 0.2])
def test_balanced_batches_are_8_positives_and_8_negatives(tmp_path, workers, positives):
    ids = range(40)
    pos = set(np.random.default_rng(0).choice(40, int(40 * positives), replace=False).tolist())
    write(tmp_path / "s.zarr", ids, positives=pos)
    ds = GraspDataset(str(tmp_path / "s.zarr"), augment="all", batch_size=16, balanced=True, buffer_blocks=2)
    ds.set_epoch(0)
    batches = list(DataLoader(ds, batch_size=None, num_workers=workers))
    assert batches
    for b in batches:
        assert b["label"].tolist().count(1) == 8 and b["label"].tolist().count(0) == 8
        assert b["image"].shape == (16, 3, SIZE, SIZE)
    counts = collections.Counter(int(j) for b in batches for j in b["index"])
    assert len(counts) == 22 * 40  # every item at least once
    labels = {int(j): int(lab) for b in batches for j, lab in zip(b["index"], b["label"], strict=True)}
    repeats = {lab: sum(counts[j] - 1 for j, x in labels.items() if x == lab) for lab in (0, 1)}
    if positives < 0.5:  # the minority is cycled to match the majority
        assert repeats[1] > repeats[0]


def test_a_window_without_both_classes_warns_and_is_dropped(tmp_path):
    write(tmp_path / "s.zarr", range(8), positives=set(range(8)))
    ds = GraspDataset(str(tmp_path / "s.zarr"), batch_size=16, balanced=True)
    with pytest.warns(UserWarning, match="only positives"):
        assert list(ds) == []


@FAST
@given(scenes=st.lists(st.lists(st.sampled_from("abcdefghij"), min_size=1, max_size=3, unique=True), min_size=1,
                       max_size=40), fraction=st.floats(0, 1), seed=st.integers(0, 1000))
def test_split_by_object_never_shares_an_object(scenes, fraction, seed):
    scenes = [tuple(s) for s in scenes]
    train, val = split_by_object(scenes, fraction, seed)
    objects = {x for s in scenes for x in s}
    assert not train & val and train | val == objects
    for s in scenes:  # a scene lies wholly on one side, so no sample leaks
        assert set(s) <= train or set(s) <= val
    assert split_by_object(list(reversed(scenes)), fraction, seed) == (train, val)
    in_train, in_val = object_mask(scenes, train), object_mask(scenes, val)
    assert not (in_train & in_val).any() and (in_train | in_val).all()
    groups = len({frozenset(s) for s in scenes}) if all(len(s) == 1 for s in scenes) else None
    if groups and groups > 1 and 0 < fraction < 1:
        assert train and val


@FAST
@given(scenes=st.lists(st.lists(st.sampled_from("abcdefghij"), min_size=1, max_size=6, unique=True), min_size=2,
                       max_size=40), fraction=st.floats(0.05, 0.95), seed=st.integers(0, 1000))
def test_a_target_split_never_shares_a_grasped_object(scenes, fraction, seed):
    scenes = [tuple(s) for s in scenes]
    train, val = split_by_object(scenes, fraction, seed, split="target")
    targets = {s[0] for s in scenes}
    assert not train & val and train | val == targets  # only grasped objects are split
    if len(targets) > 1:
        assert train and val
    in_train, in_val = object_mask(scenes, train, "target"), object_mask(scenes, val, "target")
    assert not (in_train & in_val).any() and (in_train | in_val).all()
    assert all((s[0] in val) == v for s, v in zip(scenes, in_val, strict=True))


def test_piles_chain_a_scene_split_into_one_group_and_an_unknown_split_is_refused():
    piles = [("a", "b"), ("c", "b"), ("d", "c"), ("e", "a")]
    assert split_by_object(piles, 0.3, 0) in ((frozenset("abcde"), frozenset()), (frozenset(), frozenset("abcde")))
    train, val = split_by_object(piles, 0.3, 0, split="target")
    assert len(val) == 1 and train | val == set("acde")
    with pytest.raises(DataError, match="split"):
        split_by_object(piles, 0.3, 0, split="pile")


def test_the_object_filter_splits_the_loader(data):
    train, val = split_by_object(data["paths"], 0.3, seed=0)
    assert train and val
    views = data["view"].object_ids()
    seen = {}
    for name, ids in (("train", train), ("val", val)):
        ds = GraspDataset(data["paths"], augment="all", objects=ids)
        got = [int(x["index"]) for x in items(ds)]
        assert all(set(views[j]) <= ids for j in got)
        seen[name] = set(got)
    assert not seen["train"] & seen["val"] and seen["train"] | seen["val"] == set(range(len(data["view"])))
    assert split_by_object(GraspDataset(data["paths"]), 0.3, 0) == (train, val) == \
        split_by_object(data["view"], 0.3, 0)
    with pytest.raises(DataError, match="val_fraction"):
        split_by_object(data["paths"], 1.5)


def test_pickles_without_open_stores(data):
    ds = GraspDataset(data["paths"], augment="all")
    next(iter(ds))
    assert ds._open is not None and ds._view._dataset is not None
    state = ds.__getstate__()
    assert state["_open"] is None and state["_view"].__getstate__()["_dataset"] is None
    back = pickle.loads(pickle.dumps(ds))
    assert back._open is None and type(back) is GraspDataset
    assert [int(x["index"]) for x in items(back)][:5] == [int(x["index"]) for x in items(ds)][:5]


def test_url_shards(tmp_path):
    url = f"memory://mg-torch-{uuid.uuid4().hex}/s.zarr"
    try:
        write(url, range(6))
        write(tmp_path / "f.zarr", range(10, 13))
        got = items(GraspDataset([url, f"file://{tmp_path / 'f.zarr'}"], augment="all", batch_size=8))
        assert sorted(int(x["index"]) for x in got) == list(range(22 * 9))
    finally:
        fsspec.filesystem("memory").rm(url.split("://")[1].split("/")[0], recursive=True)


def test_compact_batches_expand_to_the_full_ones(data):
    full = GraspDataset(data["paths"], augment="all", batch_size=9, shuffle=False)
    small = GraspDataset(data["paths"], augment="all", batch_size=9, shuffle=False, image_dtype="uint8",
                         targets="compact")
    a, b = next(iter(full)), next(iter(small))
    assert b["image"].dtype == torch.uint8 and b["cls"].dtype == torch.uint8 and "weight" not in b
    c = expand(b)
    assert set(c) == set(a)
    for name in a:
        assert torch.equal(a[name], c[name]), name
    u8 = next(iter(GraspDataset(data["paths"], augment="all", shuffle=False, image_dtype="uint8")))
    np.testing.assert_array_equal(u8["image"].numpy(), expected(data["view"][0])["image"] * 255)


def test_items_and_batches_cross_processes_with_their_small_fields_packed(data):
    batch = next(iter(GraspDataset(data["paths"], augment="all", batch_size=5)))
    item = next(iter(GraspDataset(data["paths"], augment="all")))
    for x in (batch, item):
        assert isinstance(x, Packed)
        back = pickle.loads(ForkingPickler.dumps(x))
        assert isinstance(back, Packed) and list(back) == list(x)
        for name in x:
            assert torch.equal(back[name], x[name]) and back[name].dtype == x[name].dtype, name
    collated = next(iter(DataLoader(GraspDataset(data["paths"], augment="all"), batch_size=4, num_workers=1)))
    assert isinstance(collated, Packed) and collated["image"].shape == (4, 3, SIZE, SIZE)


def test_bad_arguments(data, tmp_path):
    with pytest.raises(DataError, match="augmented already"):
        GraspDataset(data["aug"], augment="all")
    with pytest.raises(DataError, match="even batch_size"):
        GraspDataset(data["paths"], batch_size=15, balanced=True)
    with pytest.raises(DataError, match="even batch_size"):
        GraspDataset(data["paths"], balanced=True)
    with pytest.raises(DataError, match="mix kinds"):
        GraspDataset([data["aug"], data["paths"][0]])
    for kwargs, says in ((dict(augment="some"), "augment='some'"),
                         (dict(image_dtype="float16"), "image_dtype 'float16'"),
                         (dict(targets="tiny"), "targets 'tiny'"),
                         (dict(batch_size=0), "batch_size 0"),
                         (dict(buffer_blocks=-1), "buffer_blocks -1")):
        with pytest.raises(DataError, match=says):
            GraspDataset(data["paths"], **kwargs)
    with pytest.raises(DataError, match="no shard"):
        GraspDataset([])
    with pytest.raises(TypeError, match="num_samples"):
        len(GraspDataset(data["paths"], batch_size=4))
    assert GraspDataset(data["paths"], batch_size=4).num_samples == 16


def test_a_rank_share_is_its_slice_of_every_global_batch(tmp_path):
    """DDP: share(rank, world) yields exactly batch[rank::world] of the one-process batches, labelling only
    those items; a last batch too small for every rank is dropped on all of them."""
    from mgmodel.loader import GraspDataset

    path = tmp_path / "s.zarr"
    write_shard(path, [synthetic_episode(i, seed=2, size=32, traj_len=2) for i in range(21)], 32)
    full = list(GraspDataset(str(path), batch_size=4, seed=3, augment="random"))
    last = sum(len(b["cls"]) for b in full) % 4
    for rank in (0, 1):
        part = GraspDataset(str(path), batch_size=4, seed=3, augment="random")
        part.share(rank, 2)
        got = list(part)
        assert len(got) == len(full) - (last == 1)  # a last batch of one item cannot be shared by two ranks
        for a, b in zip(got, full):
            assert all(np.array_equal(a[k], b[k][rank::2]) for k in ("image", "cls", "weight"))
    with pytest.raises(DataError, match="share"):
        GraspDataset(str(path)).share(0, 2)
