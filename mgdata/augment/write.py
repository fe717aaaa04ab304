"""``metagrasp augment``: write every item of an :class:`~mgdata.augment.AugmentedView` into a new augmented shard.

The items go into one Zarr v3 group of kind "augmented" (:mod:`mgdata.zarr.augmented`, docs/DESIGN.md §4):
images and masks one chunk per sample in shard files of ``block`` samples (each written whole,
by one worker process, so workers never share a file), columns written once at the end, then
the commit marker ``count``, all inside ``DST.partial``, renamed to ``DST`` only when complete.
A killed run leaves no ``DST``; the next run removes the stale ``DST.partial`` (and refuses a
``DST.partial`` that is not an unfinished augmented shard). Local destinations only: the rename
is the commit.

Worker processes, not threads: measured on 2 cores (640 real episodes → 14,080 items), two
threads made 890–960 items/s (zarr's write path holds the GIL; cv2's warp, which frees it, is
a third of the work), one process 940–1,370, two processes 1,800–2,500. They are spawned, not
forked (the parent runs zarr's event-loop thread), so a calling script needs the
``if __name__ == "__main__":`` guard.
"""

from __future__ import annotations

import json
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
from mgdata.augment.transform import VARIANTS, augment, augment_depth
from mgdata.augment.view import AugmentedView, EpisodeTable, read_training, read_training_depth
from mgdata.errors import DataError
from mgdata.episode.records import AUGMENTED_SCHEMA
from mgdata.episode.schema import CURRENT
from mgdata.zarr.augmented import AUG_COLUMNS, AUG_IMAGES, AUGMENTED_KIND, SAMPLE_VIEW, AugmentedShard
from mgdata.zarr.episodes import open_dataset
from mgdata.zarr.store import (CODECS, DATASET_SCHEMA, DEFAULT_BLOCK, check_attrs, default_name, image_codecs,
                               local_root, open_store)

__all__ = ["COLUMN_CHUNK", "TASK_BLOCKS", "materialize"]

#: Columns are small (≈ 1 MiB raw per float column at 140,140 samples): few, large chunks keep files few.
COLUMN_CHUNK = 1 << 16
#: Output blocks per worker task: ~1,000 samples, reading ~47 source episodes once.
TASK_BLOCKS = 16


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
                           t.label[lo:hi], t.u[lo:hi], t.v[lo:hi], t.angle[lo:hi], t.trainable[lo:hi], (), t.has_depth)
        return cls(t.paths, partial, view.variants, block, j0, j1, src - lo, view.variant[j0:j1], sub)


_OPEN: dict = {}  # per process: the stores a worker reuses across its tasks


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # the worker processes are the parallelism


def _opened(task: _Task):
    key = (task.paths, task.partial)
    if _OPEN.get("key") != key:
        group = zarr.open_group(store=open_store(task.partial, read_only=False), mode="r+", zarr_format=3)
        arrays = {n: group[n].with_config({"write_empty_chunks": True}) for n in (*AUG_IMAGES, "depth")
                  if n in group}
        _OPEN.update(key=key, shards=open_dataset(list(task.paths)).shards, arrays=arrays)
    return _OPEN["shards"], _OPEN["arrays"]


def _read_sources(shards, table: EpisodeTable, lo: int, hi: int) -> tuple[np.ndarray, ...]:
    """Training rgb/mask (and the depth of the same view, where the table has it) of sources [lo, hi) of
    ``table``, one contiguous read per shard touched."""
    parts = []
    for k, shard in enumerate(shards):
        a, b = max(lo, table.starts[k]), min(hi, table.starts[k + 1])
        if a < b:
            off = table.starts[k]
            label = table.label[a - lo:b - lo]
            part = read_training(shard, int(a - off), int(b - off), label)
            if table.has_depth:
                part = (*part, read_training_depth(shard, int(a - off), int(b - off), label))
            parts.append(part)
    if len(parts) == 1:
        return parts[0]
    return tuple(np.concatenate(column) for column in zip(*parts))


def _write_task(task: _Task) -> tuple[int, int, np.ndarray]:
    """Augment and write items [j0, j1), one whole shard file per array per block; returns (u, v, angle)."""
    shards, arrays = _opened(task)
    rgb, mask, *depth = _read_sources(shards, task.table, 0, len(task.table.label))
    n = task.j1 - task.j0
    grasp = np.empty((n, 3), np.float64)
    img = np.empty((min(task.block, n), *rgb.shape[1:]), np.uint8)
    msk = np.empty((min(task.block, n), *mask.shape[1:]), np.bool_)
    dep = np.empty((min(task.block, n), *mask.shape[1:]), np.float32) if depth else None
    for b0 in range(0, n, task.block):
        b1 = min(b0 + task.block, n)
        for q in range(b0, b1):
            i = int(task.source[q])
            variant = task.variants[task.variant[q]]
            s = augment(task.table.sample(i, rgb[i], mask[i]), *variant)
            img[q - b0], msk[q - b0] = s.rgb, s.mask
            if dep is not None:
                dep[q - b0] = augment_depth(depth[0][i], *variant)
            grasp[q] = s.u, s.v, s.angle
        arrays["image"][task.j0 + b0:task.j0 + b1] = img[:b1 - b0]
        arrays["mask"][task.j0 + b0:task.j0 + b1] = msk[:b1 - b0]
        if dep is not None:
            arrays["depth"][task.j0 + b0:task.j0 + b1] = dep[:b1 - b0]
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
                task_blocks: int = TASK_BLOCKS, replace: bool = False) -> AugmentedShard:
    """Write every item of ``AugmentedView(sources, variants)`` to the new local shard ``dest``.

    ``replace`` allows an existing ``dest``: it stays whole until the new shard is complete, then
    the two are swapped (a kill at any point leaves the old shard or the new one, never half).

    ``workers`` processes (default: all cores; 1 = in this process) each make whole runs of
    ``task_blocks`` output blocks, reading their sources once. Returns the committed shard.
    """
    from mgdata.progress import Progress

    dest = os.fspath(dest)
    local = local_root(dest)
    if local is None:
        raise DataError(f"{dest}: augmented shards are written to local paths (the final rename is the commit); "
                        f"write locally, then copy")
    if os.path.exists(local) and not replace:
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
        bar = Progress(n, "augmenting", "sample", enabled=progress)
        for j0, j1, g in _run(tasks, workers):
            grasp[j0:j1] = g
            bar.update(j1 - j0)
        bar.close()
        src, var = view.source, view.variant
        shard_of = np.searchsorted(table.starts, src, side="right") - 1
        columns = {"u": grasp[:, 0], "v": grasp[:, 1], "angle": grasp[:, 2], "label": table.label[src],
                   "source_episode_id": table.episode_id[src], "source_shard": shard_of,
                   "source_index": src - table.starts[shard_of], "variant": var,
                   "flip": np.array([f for f, _ in view.variants], bool)[var],
                   "degrees": np.array([float(d) for _, d in view.variants])[var], "object": object_of[src]}
        for name, values in columns.items():  # every chunk stored, zeros too: an absent one is then damage
            group[name].with_config({"write_empty_chunks": True})[:] = values.astype(AUG_COLUMNS[name])
        group.update_attributes({"count": n})  # the commit marker, written last
        if os.path.lexists(local):
            aside = local.rstrip("/") + f".old-{os.getpid()}"
            os.replace(local, aside)
            os.replace(partial, local)
            shutil.rmtree(aside, ignore_errors=True)
        else:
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

    # spawn, not fork: the parent runs zarr's event-loop thread (and tqdm's monitor thread on a terminal)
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
             "kind": AUGMENTED_KIND, "shard": default_name(dest), "count": 0,
             "next_episode_id": int(table.episode_id.max()) + 1 if len(table) else 0,
             "image_height": h, "image_width": w, "has_depth": table.has_depth,
             **({"depth_view": SAMPLE_VIEW} if table.has_depth else {}),
             "arrays": [*AUG_IMAGES, *(["depth"] if table.has_depth else []), *AUG_COLUMNS],
             "provenance_schema": AUGMENTED_SCHEMA, "provenance_schema_version": CURRENT[AUGMENTED_SCHEMA],
             "sources": [{"shard": name, "path": path, "count": int(table.starts[k + 1] - table.starts[k])}
                         for k, (name, path) in enumerate(zip(table.names, table.paths))],
             "variants": [[f, d] for f, d in view.variants], "objects": [list(ids) for ids in keys],
             "source_samples": int(table.trainable.sum()), "untrainable": view.untrainable,
             "skipped_outside": [list(s) for s in view.skipped]}
    check_attrs(attrs, partial, AUGMENTED_KIND)
    group = zarr.open_group(store=open_store(partial, read_only=False), mode="w-", zarr_format=3, attributes=attrs)
    images = [("image", (h, w, 3), "uint8"), ("mask", (h, w), "bool")]
    if table.has_depth:
        images.append(("depth", (h, w), "float32"))
    for name, sample, dtype in images:
        group.create_array(name, shape=(n, *sample), dtype=dtype,
                           chunks=(1, *sample), shards=(block, *sample), compressors=image_codecs(name, codec),
                           fill_value=0)
    for name, dtype in AUG_COLUMNS.items():
        group.create_array(name, shape=(n,), dtype=dtype, chunks=(min(n, COLUMN_CHUNK),),
                           compressors=[ZstdCodec(level=3)], fill_value=0)
    return group
