"""The augmented training set (DESIGN §4: 6,370 × 22 = 140,140), lazy or materialized into Zarr.

Both forms share one index. Item j of a dataset is variant ``variant[j]`` of trainable source
sample ``source[j]``, ordered by source then by variant, so with nothing skipped
j → (j // 22, j % 22) exactly as :func:`mgdata.augment.item` says. Two kinds of pair never enter
the index, and both are counted, never dropped silently:

- an untrainable episode (reason "unconfirmed": :attr:`Episode.trainable`) yields no item at all
  (:attr:`AugmentedView.untrainable`);
- a variant whose rotation moves the grasp centre out of the image (possible only within ~14 px
  of a 224² image's corners) is skipped and listed in :attr:`AugmentedView.skipped`; it then
  shifts every later j by one, which the materialized store shares, so j stays the same item in
  both forms.

:class:`AugmentedView` augments on access. :func:`materialize` (``metagrasp augment``) writes
the same items into one Zarr v3 group of kind "augmented": images and masks one chunk per sample
in shard files of ``block`` samples (each written whole, by one worker process, so workers never
share a file), columns written once at the end, then the commit marker ``count``, all inside
``DST.partial``, renamed to ``DST`` only when complete. A killed run leaves no ``DST``; the next
run removes the stale ``DST.partial``. Local destinations only: the rename is the commit.

Worker processes, not threads: measured on 2 cores (640 real episodes → 14,080 items), two
threads made 890–960 items/s (zarr's write path holds the GIL; cv2's warp, which frees it, is
a third of the work), one process 940–1,370, two processes 1,800–2,500. They are spawned, not
forked (the parent runs zarr's event-loop thread), so a calling script needs the
``if __name__ == "__main__":`` guard.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Sequence
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from mgdata import __version__
from mgdata.augment.transform import AUGMENTED_SCHEMA, VARIANTS, augment, matrix, provenance
from mgdata.errors import DataError
from mgdata.records import TrainingSample
from mgdata.schema import CURRENT
from mgdata.zarr.episodes import (CODECS, DATASET_SCHEMA, DEFAULT_BLOCK, Dataset, ShardReader, ZarrShard, _check_attrs, _default_name,
                      _local_root, _open_group, _store, open_dataset)

AUGMENTED_KIND = "augmented"
#: Per-sample columns of an augmented shard. u, v, angle: the augmented grasp (sub-pixel centre,
#: continuous angle); source_shard indexes attrs["sources"], object indexes attrs["objects"].
AUG_COLUMNS = {"u": "float64", "v": "float64", "angle": "float64", "label": "uint8", "source_episode_id": "int64",
               "source_shard": "int16", "source_index": "int64", "variant": "int16", "flip": "bool",
               "degrees": "float64", "object": "int32"}
AUG_IMAGES = ("image", "mask")
#: Columns are small (≈ 1 MiB raw per float column at 140,140 samples): few, large chunks keep files few.
COLUMN_CHUNK = 1 << 16
#: Output blocks per worker task: ~1,000 samples, reading ~47 source episodes once.
TASK_BLOCKS = 16


def check_variants(variants: Sequence) -> tuple[tuple[bool, float], ...]:
    """The variants as (flip, degrees) pairs, refused when empty, repeated or out of augment()'s range."""
    out = []
    for pair in variants:
        try:
            flip, degrees = pair
        except (TypeError, ValueError):
            raise DataError(f"variants: {pair!r} is not a (flip, degrees) pair") from None
        if not isinstance(flip, (bool, np.bool_)):
            raise DataError(f"variants: flip {flip!r} must be a bool")
        if isinstance(degrees, (bool, np.bool_)) or not isinstance(degrees, (int, float, np.integer, np.floating)) \
                or not (math.isfinite(degrees) and -180 <= degrees <= 180):
            raise DataError(f"variants: degrees {degrees!r} must be a number in [-180, 180]")
        out.append((bool(flip), int(degrees) if isinstance(degrees, (int, np.integer)) else float(degrees)))
    if not out:
        raise DataError("variants: at least one (flip, degrees) pair is needed")
    if len({(f, float(d)) for f, d in out}) != len(out):
        raise DataError("variants: a (flip, degrees) pair is listed twice")
    return tuple(out)


_SCENES: dict[tuple[str, int, int], tuple[np.ndarray, tuple]] = {}


def _scene_columns(shard: ZarrShard) -> tuple[np.ndarray, tuple[tuple[str, ...], ...]]:
    """(trainable, object ids) per sample, from the episodes' raw JSON (so an older episode minor reads too).

    Cached per process: parsing is the slow part of opening a dataset (≈ 0.5 ms a real episode,
    its trajectory included), and a shard's committed samples never change.
    """
    key = (shard.path, len(shard), shard.attrs["next_episode_id"])
    if key not in _SCENES:
        metas = shard.metas()
        _SCENES[key] = (np.array([m["grasp"]["reason"] != "unconfirmed" for m in metas], bool),
                        tuple(tuple(o["id"] for o in m["scene"]["objects"]) for m in metas))
    return _SCENES[key]


@dataclass(frozen=True)
class EpisodeTable:
    """Per-sample columns of an episode dataset, read once and without images: all a planner needs."""

    paths: tuple[str, ...]
    names: tuple[str, ...]
    starts: np.ndarray  # shard k holds global samples [starts[k], starts[k + 1])
    blocks: tuple[int, ...]  # samples per shard file, per shard
    height: int
    width: int
    episode_id: np.ndarray
    label: np.ndarray
    u: np.ndarray
    v: np.ndarray
    angle: np.ndarray
    trainable: np.ndarray
    objects: tuple[tuple[str, ...], ...]

    @classmethod
    def read(cls, dataset: Dataset) -> "EpisodeTable":
        scenes = [_scene_columns(s) for s in dataset.shards]
        attrs = dataset.shards[0].attrs if dataset.shards else {"image_height": 1, "image_width": 1}
        return cls(
            paths=tuple(s.path for s in dataset.shards), names=tuple(s.name for s in dataset.shards),
            starts=np.cumsum([0, *(len(s) for s in dataset.shards)]),
            blocks=tuple(s.block_size for s in dataset.shards),
            height=attrs["image_height"], width=attrs["image_width"],
            episode_id=dataset.column("episode_id"), label=dataset.column("label"), u=dataset.column("u"),
            v=dataset.column("v"), angle=dataset.column("angle"),
            trainable=np.concatenate([t for t, _ in scenes]) if scenes else np.zeros(0, bool),
            objects=tuple(ids for _, objects in scenes for ids in objects))

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, i: int) -> tuple[int, int]:
        k = int(np.searchsorted(self.starts, i, side="right")) - 1
        return k, int(i - self.starts[k])

    def sample(self, i: int, rgb: np.ndarray, mask: np.ndarray) -> TrainingSample:
        """Sample i's training sample around its images, with the scalar types Episode.sample() gives."""
        return TrainingSample(rgb, mask, int(self.u[i]), int(self.v[i]), float(self.angle[i]), int(self.label[i]))


def read_training(shard: ZarrShard, start: int, stop: int, label: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """rgb and mask of the training samples of episodes [start, stop) in whole-block reads: the post-grasp
    images of a success, the pre-grasp ones of a failure (as :meth:`Episode.sample`)."""
    ok = np.asarray(label, bool)
    names = (["post_rgb", "post_mask"] if ok.any() else []) + (["pre_rgb", "pre_mask"] if not ok.all() else [])
    data = shard.block(start, stop, names or ["pre_rgb", "pre_mask"])
    if ok.all() and len(ok):
        return data["post_rgb"], data["post_mask"]
    if not ok.any():
        return data["pre_rgb"], data["pre_mask"]
    return (np.where(ok[:, None, None, None], data["post_rgb"], data["pre_rgb"]),
            np.where(ok[:, None, None], data["post_mask"], data["pre_mask"]))


def _inside(M: np.ndarray, u: float, v: float, height: int, width: int) -> bool:
    """augment()'s own test that the centre stays in the image, for one sample."""
    x, y = M @ (float(u), float(v), 1.0)
    return bool(-0.5 <= x < width - 0.5 and -0.5 <= y < height - 0.5)


def landing(table: EpisodeTable, variants: Sequence[tuple[bool, float]]) -> np.ndarray:
    """(samples, variants) bool: whether each variant keeps the grasp centre in the image. Vectorized, with
    the few samples within 1e-6 px of the border re-tested exactly as augment() tests them."""
    u, v = table.u.astype(np.float64), table.v.astype(np.float64)
    h, w = table.height, table.width
    out = np.zeros((len(u), len(variants)), bool)
    for k, (flip, degrees) in enumerate(variants):
        M = matrix(h, w, flip, degrees)
        x, y = M[0, 0] * u + M[0, 1] * v + M[0, 2], M[1, 0] * u + M[1, 1] * v + M[1, 2]
        out[:, k] = (-0.5 <= x) & (x < w - 0.5) & (-0.5 <= y) & (y < h - 0.5)
        margin = np.minimum.reduce([np.abs(x + 0.5), np.abs(x - (w - 0.5)), np.abs(y + 0.5), np.abs(y - (h - 0.5))])
        for i in np.flatnonzero(margin < 1e-6):
            out[i, k] = _inside(M, u[i], v[i], h, w)
    return out


def _as_dataset(dataset_or_paths) -> Dataset:
    return dataset_or_paths if isinstance(dataset_or_paths, Dataset) else open_dataset(dataset_or_paths)


class AugmentedView(Sequence):
    """Item j → augment() of its source's training sample under its variant, computed on access.

    Holds no open store when pickled: each process reopens the shards on first access.
    """

    def __init__(self, dataset_or_paths, variants: Sequence = VARIANTS):
        dataset = _as_dataset(dataset_or_paths)
        self._dataset, self._pid = dataset, os.getpid()
        self.table = EpisodeTable.read(dataset)
        self.variants = check_variants(variants)
        self.inside = landing(self.table, self.variants)
        trainable = self.table.trainable[:, None]
        self.source, self.variant = (a.astype(np.int64) for a in np.nonzero(self.inside & trainable))
        rows, cols = np.nonzero(~self.inside & trainable)
        #: (source episode id, flip, degrees) of each variant left out because the grasp would leave the image.
        self.skipped = tuple((int(self.table.episode_id[i]), *self.variants[k]) for i, k in zip(rows, cols))
        #: Episodes without a training sample (unconfirmed grasps), hence without items.
        self.untrainable = int((~self.table.trainable).sum())

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_dataset": None}

    def _shards(self) -> list[ZarrShard]:
        if self._dataset is None or self._pid != os.getpid():
            self._dataset, self._pid = open_dataset(list(self.table.paths)), os.getpid()
        return self._dataset.shards

    def __len__(self) -> int:
        return len(self.source)

    def _index(self, j) -> int:
        j = int(j)
        if j < 0:
            j += len(self)
        if not 0 <= j < len(self):
            raise IndexError(f"augmented item {j} is outside [0, {len(self)})")
        return j

    def item(self, j: int) -> tuple[int, bool, float]:
        """(global index of the source episode in the dataset, flip, degrees) of item j."""
        j = self._index(j)
        return (int(self.source[j]), *self.variants[self.variant[j]])

    def __getitem__(self, j: int) -> TrainingSample:
        i, flip, degrees = self.item(j)
        k, local = self.table.locate(i)
        rgb, mask = read_training(self._shards()[k], local, local + 1, self.table.label[i:i + 1])
        return augment(self.table.sample(i, rgb[0], mask[0]), flip, degrees)

    def provenance(self, j: int) -> dict:
        """The schema-valid provenance record (metagrasp.augmented_sample) of item j."""
        i, flip, degrees = self.item(j)
        return provenance(int(self.table.episode_id[i]), self.table.names[self.table.locate(i)[0]], flip, degrees)

    def labels(self) -> np.ndarray:
        return self.table.label[self.source]

    def object_ids(self) -> list[tuple[str, ...]]:
        """Per item, the ids of its scene's objects (for object-level splits)."""
        return [self.table.objects[i] for i in self.source]


class AugmentedShard(ShardReader):
    """Read one materialized augmented shard: items [0, count) in the lazy view's order."""

    KIND = AUGMENTED_KIND

    def __init__(self, path_or_url: str | os.PathLike):
        super().__init__(path_or_url)
        attrs, group = self._attrs, self._group
        h, w = attrs["image_height"], attrs["image_width"]
        layout = {"image": ((h, w, 3), "uint8"), "mask": ((h, w), "bool"),
                  **{name: ((), dtype) for name, dtype in AUG_COLUMNS.items()}}
        self._arrays = {}
        for name, (sample, dtype) in layout.items():
            try:
                arr = group[name]
            except KeyError:
                raise DataError(f"{self.path}: array {name!r} is missing; not a complete augmented shard") from None
            if not isinstance(arr, zarr.Array) or arr.shape[1:] != sample or arr.dtype != np.dtype(dtype):
                raise DataError(f"{self.path}: {name!r} is not a {dtype} array of {sample} per sample")
            if arr.shape[0] < self._count:
                raise DataError(f"{self.path}: array {name!r} holds {arr.shape[0]} samples but count is {self._count}")
            self._arrays[name] = arr

    @property
    def fields(self) -> tuple[str, ...]:
        return (*AUG_IMAGES, *AUG_COLUMNS)

    @property
    def block_size(self) -> int:
        return self._arrays["image"].shards[0]

    def block(self, start: int, stop: int, fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Items [start, stop) as one contiguous read per array (``fields``: which, default all)."""
        if not 0 <= start <= stop <= self._count:
            raise IndexError(f"{self.path}: block [{start}, {stop}) is outside [0, {self._count})")
        names = self.fields if fields is None else tuple(fields)
        unknown = [n for n in names if n not in self._arrays]
        if unknown:
            raise DataError(f"{self.path}: no array {unknown[0]!r}; the shard has {', '.join(self.fields)}")
        return {name: self.column(name)[start:stop] if name in AUG_COLUMNS else self._arrays[name][start:stop]
                for name in names}

    def column(self, name: str) -> np.ndarray:
        """One per-item column over [0, count), read whole once."""
        if name not in AUG_COLUMNS:
            raise DataError(f"{self.path}: {name!r} is not a column; columns are {', '.join(AUG_COLUMNS)}")
        if name not in self._columns:
            arr = self._arrays[name][:self._count]
            arr.flags.writeable = False
            self._columns[name] = arr
        return self._columns[name]

    def sample(self, j: int) -> TrainingSample:
        """Item j as the augmented training sample the lazy view gives for the same j."""
        j = int(j) + (self._count if int(j) < 0 else 0)
        d = self.block(j, j + 1)
        return TrainingSample(d["image"][0], d["mask"][0], float(d["u"][0]), float(d["v"][0]), float(d["angle"][0]),
                              int(d["label"][0]))

    def provenance(self, j: int) -> dict:
        j = int(j) + (self._count if int(j) < 0 else 0)
        if not 0 <= j < self._count:
            raise IndexError(f"{self.path}: item {j} is outside [0, {self._count})")
        shard = self._attrs["sources"][int(self.column("source_shard")[j])]["shard"]
        return provenance(int(self.column("source_episode_id")[j]), shard, bool(self.column("flip")[j]),
                          float(self.column("degrees")[j]))

    def labels(self) -> np.ndarray:
        return self.column("label")

    def nbytes(self) -> tuple[int, int]:
        """(bytes stored, bytes uncompressed) of all arrays; their quotient is the compression ratio."""
        return sum(a.nbytes_stored() for a in self._arrays.values()), sum(a.nbytes for a in self._arrays.values())

    def object_ids(self) -> list[tuple[str, ...]]:
        keys = [tuple(ids) for ids in self._attrs["objects"]]
        return [keys[k] for k in self.column("object")]


def shard_kind(path_or_url: str | os.PathLike) -> str:
    """The ``kind`` root attribute of a metagrasp shard ("episodes" or "augmented")."""
    group = _open_group(os.fspath(path_or_url), read_only=True)
    kind = None if group is None else group.attrs.get("kind")
    if kind not in ("episodes", AUGMENTED_KIND):
        raise DataError(f"{os.fspath(path_or_url)}: not a metagrasp shard (no kind 'episodes' or 'augmented')")
    return kind


def open_shard(path_or_url: str | os.PathLike) -> ZarrShard | AugmentedShard:
    """An episode or augmented shard, whichever the store holds."""
    return AugmentedShard(path_or_url) if shard_kind(path_or_url) == AUGMENTED_KIND else ZarrShard(path_or_url)


# ---- materialization ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Task:
    """Items [j0, j1) (whole output blocks) and what a worker needs to make them, with no open store."""

    paths: tuple[str, ...]
    partial: str
    variants: tuple[tuple[bool, float], ...]
    block: int
    j0: int
    j1: int
    source: np.ndarray  # global source index per item
    variant: np.ndarray
    table: EpisodeTable  # only the task's sources [source[0], source[-1]], renumbered from 0, no objects

    @classmethod
    def make(cls, view: "AugmentedView", partial: str, block: int, j0: int, j1: int) -> "_Task":
        t, src = view.table, view.source[j0:j1]
        lo, hi = int(src[0]), int(src[-1]) + 1
        sub = EpisodeTable(t.paths, t.names, t.starts - lo, t.blocks, t.height, t.width, t.episode_id[lo:hi],
                           t.label[lo:hi], t.u[lo:hi], t.v[lo:hi], t.angle[lo:hi], t.trainable[lo:hi], ())
        return cls(t.paths, partial, view.variants, block, j0, j1, src - lo, view.variant[j0:j1], sub)


_OPEN: dict = {}  # per process: the stores a worker reuses across its tasks


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # the worker processes are the parallelism


def _opened(task: _Task):
    key = (task.paths, task.partial)
    if _OPEN.get("key") != key:
        group = zarr.open_group(store=_store(task.partial, read_only=False), mode="r+", zarr_format=3)
        arrays = {n: group[n].with_config({"write_empty_chunks": True}) for n in AUG_IMAGES}
        _OPEN.update(key=key, shards=open_dataset(list(task.paths)).shards, arrays=arrays)
    return _OPEN["shards"], _OPEN["arrays"]


def _read_sources(shards, table: EpisodeTable, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    """Training rgb/mask of sources [lo, hi) of ``table``, one contiguous read per shard touched."""
    parts = []
    for k, shard in enumerate(shards):
        a, b = max(lo, table.starts[k]), min(hi, table.starts[k + 1])
        if a < b:
            off = table.starts[k]
            parts.append(read_training(shard, int(a - off), int(b - off), table.label[a - lo:b - lo]))
    if len(parts) == 1:
        return parts[0]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _write_task(task: _Task) -> tuple[int, int, np.ndarray]:
    """Augment and write items [j0, j1), one whole shard file per array per block; returns (u, v, angle)."""
    shards, arrays = _opened(task)
    rgb, mask = _read_sources(shards, task.table, 0, len(task.table.label))
    n = task.j1 - task.j0
    grasp = np.empty((n, 3), np.float64)
    img = np.empty((min(task.block, n), *rgb.shape[1:]), np.uint8)
    msk = np.empty((min(task.block, n), *mask.shape[1:]), np.bool_)
    for b0 in range(0, n, task.block):
        b1 = min(b0 + task.block, n)
        for q in range(b0, b1):
            i = int(task.source[q])
            s = augment(task.table.sample(i, rgb[i], mask[i]), *task.variants[task.variant[q]])
            img[q - b0], msk[q - b0] = s.rgb, s.mask
            grasp[q] = s.u, s.v, s.angle
        arrays["image"][task.j0 + b0:task.j0 + b1] = img[:b1 - b0]
        arrays["mask"][task.j0 + b0:task.j0 + b1] = msk[:b1 - b0]
    return task.j0, task.j1, grasp


def _clear_partial(partial: str) -> None:
    """Remove a killed run's ``DST.partial``, but only if it is what this writer makes (or an empty folder)."""
    if not os.path.exists(partial):
        return
    try:
        with open(os.path.join(partial, "zarr.json")) as f:
            attrs = json.load(f).get("attributes", {})
    except (OSError, ValueError):
        attrs = {}
    ours = attrs.get("schema") == DATASET_SCHEMA and attrs.get("kind") == AUGMENTED_KIND
    if not (ours or (os.path.isdir(partial) and not os.listdir(partial))):
        raise DataError(f"{partial}: exists and is not an unfinished augmented shard; remove it or choose another DST")
    shutil.rmtree(partial)


def materialize(sources, dest: str | os.PathLike, *, block: int = DEFAULT_BLOCK, workers: int | None = None,
                codec: str = "lz4", variants: Sequence = VARIANTS, progress: bool = True,
                task_blocks: int = TASK_BLOCKS) -> AugmentedShard:
    """Write every item of ``AugmentedView(sources, variants)`` to the new local shard ``dest``.

    ``workers`` processes (default: all cores; 1 = in this process) each make whole runs of
    ``task_blocks`` output blocks, reading their sources once. Returns the committed shard.
    """
    from tqdm import tqdm

    dest = os.fspath(dest)
    local = _local_root(dest)
    if local is None:
        raise DataError(f"{dest}: augmented shards are written to local paths (the final rename is the commit); "
                        f"write locally, then copy")
    if os.path.exists(local):
        raise DataError(f"{dest}: already exists; choose a new output path")
    if codec not in CODECS:
        raise DataError(f"codec: {codec!r} is not one of {', '.join(CODECS)}")
    if block < 1 or task_blocks < 1:
        raise DataError(f"block: {block} and task_blocks: {task_blocks} must be at least 1")
    view = AugmentedView(sources, variants)
    table, n = view.table, len(view)
    if n == 0:
        raise DataError(f"no augmented samples to write: {len(table)} source episodes, {view.untrainable} untrainable, "
                        f"{len(view.skipped)} variants skipped")
    partial = local.rstrip("/") + ".partial"
    _clear_partial(partial)
    workers = max(1, min(workers or os.cpu_count() or 1, -(-n // (block * task_blocks))))
    keys: dict[tuple[str, ...], int] = {}
    object_of = np.array([keys.setdefault(ids, len(keys)) for ids in table.objects], np.int32)
    try:
        group = _create(partial, dest, view, block, codec, keys)
        step = block * task_blocks
        tasks = [_Task.make(view, partial, block, j0, min(j0 + step, n)) for j0 in range(0, n, step)]
        grasp = np.empty((n, 3), np.float64)
        with tqdm(total=n, desc="augmenting", unit="sample", disable=None if progress else True) as bar:
            for j0, j1, g in _run(tasks, workers):
                grasp[j0:j1] = g
                bar.update(j1 - j0)
        src, var = view.source, view.variant
        shard_of = np.searchsorted(table.starts, src, side="right") - 1
        columns = {"u": grasp[:, 0], "v": grasp[:, 1], "angle": grasp[:, 2], "label": table.label[src],
                   "source_episode_id": table.episode_id[src], "source_shard": shard_of,
                   "source_index": src - table.starts[shard_of], "variant": var,
                   "flip": np.array([f for f, _ in view.variants], bool)[var],
                   "degrees": np.array([float(d) for _, d in view.variants])[var], "object": object_of[src]}
        for name, values in columns.items():
            group[name][:] = values.astype(AUG_COLUMNS[name])
        group.update_attributes({"count": n})  # the commit marker, written last
        os.replace(partial, local)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return AugmentedShard(dest)


def _run(tasks: list[_Task], workers: int):
    """Results of the tasks as they finish; on the first error every worker is stopped before it re-raises."""
    if workers == 1:
        try:
            yield from map(_write_task, tasks)
        finally:
            _OPEN.clear()
        return
    import multiprocessing

    # spawn, not fork: the parent runs zarr's event-loop thread and tqdm's monitor thread
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init)
    try:
        pending = {pool.submit(_write_task, t) for t in tasks}
        while pending:
            done, pending = wait(pending, return_when=FIRST_EXCEPTION)
            for f in done:
                yield f.result()
    except BrokenProcessPool:
        raise DataError("a worker process died (killed, out of memory, or a calling script without the "
                        "`if __name__ == '__main__':` guard that spawned workers need); nothing was written") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _create(partial: str, dest: str, view: AugmentedView, block: int, codec: str,
            keys: dict[tuple[str, ...], int]) -> zarr.Group:
    table, n = view.table, len(view)
    h, w = table.height, table.width
    attrs = {"schema": DATASET_SCHEMA, "schema_version": CURRENT[DATASET_SCHEMA], "software_version": __version__,
             "kind": AUGMENTED_KIND, "shard": _default_name(dest), "count": 0,
             "next_episode_id": int(table.episode_id.max()) + 1 if len(table) else 0,
             "image_height": h, "image_width": w, "has_depth": False, "arrays": [*AUG_IMAGES, *AUG_COLUMNS],
             "provenance_schema": AUGMENTED_SCHEMA, "provenance_schema_version": CURRENT[AUGMENTED_SCHEMA],
             "sources": [{"shard": name, "path": path, "count": int(table.starts[k + 1] - table.starts[k])}
                         for k, (name, path) in enumerate(zip(table.names, table.paths))],
             "variants": [[f, d] for f, d in view.variants], "objects": [list(ids) for ids in keys],
             "source_samples": int(table.trainable.sum()), "untrainable": view.untrainable,
             "skipped_outside": [list(s) for s in view.skipped]}
    _check_attrs(attrs, partial, AUGMENTED_KIND)
    group = zarr.open_group(store=_store(partial, read_only=False), mode="w-", zarr_format=3, attributes=attrs)
    for name, sample in (("image", (h, w, 3)), ("mask", (h, w))):
        group.create_array(name, shape=(n, *sample), dtype="uint8" if name == "image" else "bool",
                           chunks=(1, *sample), shards=(block, *sample), compressors=CODECS[codec], fill_value=0)
    for name, dtype in AUG_COLUMNS.items():
        group.create_array(name, shape=(n,), dtype=dtype, chunks=(min(n, COLUMN_CHUNK),),
                           compressors=[ZstdCodec(level=3)], fill_value=0)
    return group
