"""Zarr v3 shards of grasp episodes: the training format (docs/DESIGN.md §4).

One shard is one Zarr v3 group. Every array runs along a sample axis N:

* images ``pre_rgb``/``post_rgb`` (N, H, W, 3) uint8, ``pre_mask``/``post_mask`` (N, H, W) bool and,
  only in a shard with depth, ``depth`` (N, H, W) float32, the pre-grasp view's, and ``post_depth``,
  the post view's (the view ``post_rgb`` shows; shards written before episode v1.5 lack it). One
  sample is one chunk, and the sharding codec packs ``block`` samples into one file, so a dataset
  stays at a few files per ``block`` samples while one sample can still be read alone;
* small per-sample columns (``episode_id``, ``label``, ``u``, ``v``, ``angle_index``, ``angle``) so
  a sampler can see labels and ids without touching an image, and ``meta``: the episode's JSON
  (``json.dumps(episode.meta())``) as a variable-length UTF-8 string, the source of truth from
  which :meth:`ZarrShard.episode` rebuilds the exact episode. Each column chunk holds ``block``
  samples.

Crash safety: rewriting part of a shard file costs as much as writing all of it, so the writer
buffers episodes and writes whole blocks, aligned with the shard files, one call per array. Only
then does it raise the root attribute ``count``: the commit marker. Readers trust samples
[0, count) and nothing else, so a killed writer leaves the last committed prefix. This relies on
each file being replaced atomically, which holds for local paths (zarr's LocalStore writes a
temporary file and renames it; ``file://`` URLs are served by it too) and for object stores
(whole-object PUTs); other fsspec file systems may tear the file being written. One writer per
shard at a time: parallel collectors each write their own shard.

Integrity: every image chunk ends in a crc32c (shards written before it read as they did), so
a flipped byte fails to decode instead of changing a pixel; and because the writer stores every
chunk, zeros included, a reader refuses an absent chunk (a missing file, or an entry its shard
file's index marks absent) rather than take zarr's fill value for data. Either is one DataError
naming the array and the samples.

Reads are contiguous slices only: on a sharded array a fancy (orthogonal) selection costs about
15 ms per sample against about 0.5 ms in a slice.
"""

from __future__ import annotations

import bisect
import json
import os
from collections.abc import Iterator, Sequence

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from mgdata import __version__
from mgdata.errors import DataError
from mgdata.episode.records import EPISODE_SCHEMA, Episode
from mgdata.episode.schema import CURRENT
from mgdata.zarr.store import (CODECS, COLUMNS, DATASET_SCHEMA, DEFAULT_BLOCK, KIND, META, StoredChunks, array_names,
                               check_attrs, default_name, has_post_depth, image_arrays, image_codecs, local_root,
                               open_arrays, open_group, open_store, read_samples, remove_partials, stored_images)

__all__ = ["COLUMNS", "DATASET_SCHEMA", "DEFAULT_BLOCK", "KIND", "WRITER_KEYS", "Dataset", "ShardReader", "ZarrShard",
           "ZarrWriter", "open_dataset", "parse_meta"]

#: Root attributes the writer owns; ``attrs`` passed in may set the shard name and free-form keys only.
WRITER_KEYS = frozenset({"schema", "schema_version", "software_version", "kind", "count", "next_episode_id",
                         "image_height", "image_width", "has_depth", "arrays", "episode_schema_version"})
#: Arrays grow in steps of this many blocks: a resize rewrites every array's metadata (~1.5 ms each).
_CAPACITY_BLOCKS = 64


def _column_values(e: Episode) -> dict:
    g = e.grasp
    return {"episode_id": e.episode_id, "label": e.label, "u": g.u, "v": g.v, "angle_index": g.angle_index,
            "angle": g.angle}


class ZarrWriter:
    """Append episodes to a shard, creating it or resuming at its committed ``count``.

    Episodes are copied into per-array block buffers as they arrive (so a caller may reuse its
    image buffers) and written when a block's end is reached, then committed by raising
    ``count``. Episode ids must increase; a resumed writer accepts ids from ``next_episode_id``.
    An existing shard keeps its layout (block, codecs); ``image_size`` and ``has_depth`` must
    match it. ``post_depth``: the shard stores the post view's depth too (default: a new shard with
    depth does, an existing one as it was made); every episode must then carry it, and only then.
    ``checksums``: a crc32c per image chunk (the default); False writes the layout of
    shards made before it, for tests and for measuring its cost.
    """

    def __init__(self, path: str | os.PathLike, *, block: int = DEFAULT_BLOCK, attrs: dict | None = None,
                 image_size: tuple[int, int] = (224, 224), has_depth: bool = False, codec: str = "lz4",
                 checksums: bool = True, post_depth: bool | None = None):
        self.path = os.fspath(path)
        attrs = dict(attrs or {})
        owned = sorted(WRITER_KEYS & attrs.keys())
        if owned:
            raise DataError(f"attrs: {', '.join(owned)} set by the writer; pass only shard and free-form keys")
        if codec not in CODECS:
            raise DataError(f"codec: {codec!r} is not one of {', '.join(CODECS)}")
        if block < 1:
            raise DataError(f"block: {block} must be at least 1")
        height, width = (int(x) for x in image_size)
        self._group = open_group(self.path, read_only=False)
        if self._group is None:
            post = bool(has_depth) and (post_depth is None or bool(post_depth))
            self._group = self._create(attrs, block, height, width, bool(has_depth), post)
        stored = dict(self._group.attrs)
        check_attrs(stored, self.path)
        post = has_post_depth(stored)
        if post_depth is not None and bool(post_depth) != post and stored["has_depth"]:
            raise DataError(f"{self.path}: the shard {'stores' if post else 'has no'} post_depth (the post view's "
                            f"depth; shards written before episode v1.5 have none); the writer was asked for "
                            f"{'it' if post_depth else 'none'}: write into a new shard")
        if (stored["image_height"], stored["image_width"], stored["has_depth"]) != (height, width, bool(has_depth)):
            raise DataError(f"{self.path}: the shard holds {stored['image_width']}x{stored['image_height']} images "
                            f"(depth: {stored['has_depth']}); the writer was asked for {width}x{height} "
                            f"(depth: {has_depth})")
        self._count = stored["count"]
        self._next_id = stored["next_episode_id"]
        self._arrays = self._prepare_arrays(stored, codec, block, checksums)
        if attrs.keys() - stored.keys() or any(stored[k] != v for k, v in attrs.items() if k in stored):
            merged = {**stored, **attrs}
            check_attrs(merged, self.path)
            self._group.update_attributes(merged)
        self._block = self._arrays["pre_rgb"].shards[0]
        self._capacity_step = _CAPACITY_BLOCKS * self._block
        self._resize(self._count)  # drop what a killed writer left beyond the commit
        self._images = image_arrays(height, width, bool(has_depth), post)
        layout = {**self._images, **{name: ((), dtype) for name, dtype in COLUMNS.items()}}
        self._buffers = {name: np.empty((self._block, *shape), dtype) for name, (shape, dtype) in layout.items()}
        self._meta: list[str] = []
        self._closed = False

    def _create(self, attrs: dict, block: int, height: int, width: int, has_depth: bool,
                post_depth: bool) -> zarr.Group:
        """Write the root attributes (count 0) first; the arrays follow in :meth:`_prepare_arrays`."""
        local = local_root(self.path)
        if local and os.path.isdir(local) and os.listdir(local):
            raise DataError(f"{self.path}: the folder is not empty and holds no Zarr group; choose a new path")
        root = {"schema": DATASET_SCHEMA, "schema_version": CURRENT[DATASET_SCHEMA], "software_version": __version__,
                "kind": KIND, "shard": default_name(self.path), "count": 0, "next_episode_id": 0,
                "image_height": height, "image_width": width, "has_depth": has_depth,
                "arrays": array_names(has_depth, post_depth), "episode_schema_version": CURRENT[EPISODE_SCHEMA],
                **attrs}
        check_attrs(root, self.path)
        try:
            return zarr.open_group(store=open_store(self.path, read_only=False), mode="w-", zarr_format=3,
                                   attributes=root)
        except (ValueError, FileExistsError) as e:
            raise DataError(f"{self.path}: cannot create a shard here ({type(e).__name__}); choose a new path") \
                from None

    def _prepare_arrays(self, attrs: dict, codec: str, block: int, checksums: bool) -> dict[str, zarr.Array]:
        """Open the arrays for appending; an empty shard (count 0) gets them (re)created in the asked layout."""
        if attrs["count"] == 0:
            arrays = self._create_arrays(attrs, codec, block, checksums)
        else:
            arrays = open_arrays(self._group, attrs, self.path, allow_missing=False)
            remove_partials(self.path)
        return {name: arr.with_config({"write_empty_chunks": True}) for name, arr in arrays.items()}

    def _create_arrays(self, attrs: dict, codec: str, block: int, checksums: bool) -> dict[str, zarr.Array]:
        arrays = {}
        images = stored_images(attrs)
        for name, (sample, dtype) in images.items():
            arrays[name] = self._group.create_array(
                name, shape=(0, *sample), dtype=dtype, chunks=(1, *sample), shards=(block, *sample),
                compressors=image_codecs(name, codec, checksums), fill_value=0, overwrite=True)
        for name, dtype in COLUMNS.items():
            arrays[name] = self._group.create_array(name, shape=(0,), dtype=dtype, chunks=(block,),
                                                    compressors=[ZstdCodec(level=1)], fill_value=0, overwrite=True)
        arrays[META] = self._group.create_array(META, shape=(0,), dtype=str, chunks=(block,),
                                                compressors=[ZstdCodec(level=3)], overwrite=True)
        return arrays

    @property
    def count(self) -> int:
        """Episodes committed so far (buffered ones not included)."""
        return self._count

    @property
    def pending(self) -> int:
        """Episodes appended but not yet committed."""
        return len(self._meta)

    @property
    def next_episode_id(self) -> int:
        """The smallest id the next appended episode may carry."""
        return self._next_id

    @property
    def block(self) -> int:
        return self._block

    def append(self, episode: Episode) -> None:
        if self._closed:
            raise DataError(f"{self.path}: the writer is closed")
        if not isinstance(episode, Episode):
            raise DataError(f"append: expected an Episode, got {type(episode).__name__}")
        eid, cam, (h, w) = episode.episode_id, episode.camera, self._images["pre_rgb"][0][:2]
        if (cam.height, cam.width) != (h, w):
            raise DataError(f"episode {eid}: image size {cam.width}x{cam.height}, the shard holds {w}x{h}")
        if (episode.depth is not None) != ("depth" in self._images):
            raise DataError(f"episode {eid}: depth {'present' if episode.depth is not None else 'missing'}, "
                            f"the shard's has_depth is {'depth' in self._images}")
        if (episode.post_depth is not None) != ("post_depth" in self._images):
            raise DataError(f"episode {eid}: post_depth {'present' if episode.post_depth is not None else 'missing'}, "
                            f"the shard {'stores' if 'post_depth' in self._images else 'has no'} post_depth "
                            f"(shards with depth written before episode v1.5 have none): write into a new shard")
        if eid < self._next_id:
            raise DataError(f"episode {eid}: ids must increase; the next id may be {self._next_id} or more")
        meta = json.dumps(episode.meta())
        k = len(self._meta)
        for name in self._images:
            self._buffers[name][k] = getattr(episode, name)
        for name, value in _column_values(episode).items():
            self._buffers[name][k] = value
        self._meta.append(meta)
        self._next_id = episode.episode_id + 1
        if (self._count + len(self._meta)) % self._block == 0:
            self._write()

    def flush(self) -> None:
        """Write and commit what is buffered now, even part of a block (that shard file is rewritten later)."""
        self._write()

    def close(self) -> None:
        """Commit the buffered tail and trim the arrays to ``count``; the shard can be reopened to append more."""
        if not self._closed:
            self._write()
            self._resize(self._count)
            self._closed = True

    def __enter__(self) -> "ZarrWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _resize(self, n: int) -> None:
        """Set every array's length; samples beyond ``count`` are never trusted, so any order is safe."""
        for arr in self._arrays.values():
            if arr.shape[0] != n:
                arr.resize((n, *arr.shape[1:]))

    def _write(self) -> None:
        n = len(self._meta)
        if n == 0:
            return
        start, stop = self._count, self._count + n
        if self._arrays[META].shape[0] < stop:
            self._resize(-(-stop // self._capacity_step) * self._capacity_step)
        for name, buf in self._buffers.items():
            self._arrays[name][start:stop] = buf[:n]
        self._arrays[META][start:stop] = np.array(self._meta, dtype=object)
        self._group.update_attributes({"count": stop, "next_episode_id": self._next_id})
        self._count = stop
        self._meta.clear()


class ShardReader:
    """What every shard reader shares: the root group opened read-only, its checked root
    attributes, and the committed count. Subclasses open their own arrays."""

    KIND = KIND

    def __init__(self, path_or_url: str | os.PathLike):
        self.path = os.fspath(path_or_url)
        self._group = open_group(self.path, read_only=True)
        if self._group is None:
            raise DataError(f"{self.path}: no Zarr store here; expected a metagrasp shard")
        attrs = dict(self._group.attrs)
        if "schema" not in attrs:
            raise DataError(f"{self.path}: a Zarr group without metagrasp root attributes; not a metagrasp shard")
        check_attrs(attrs, self.path, self.KIND)
        self._attrs, self._count = attrs, attrs["count"]
        self._columns: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return self._count

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.path!r}, count={self._count})"

    @property
    def attrs(self) -> dict:
        """A copy of the root attributes as read at open."""
        return json.loads(json.dumps(self._attrs))

    @property
    def name(self) -> str:
        return self._attrs["shard"]

    def _block_names(self, start: int, stop: int, fields: Sequence[str] | None) -> tuple[str, ...]:
        """The fields a block read asks for, once its range and names are checked."""
        if not 0 <= start <= stop <= self._count:
            raise IndexError(f"{self.path}: block [{start}, {stop}) is outside [0, {self._count})")
        names = self.fields if fields is None else tuple(fields)
        unknown = [n for n in names if n not in self.fields]
        if unknown:
            raise DataError(f"{self.path}: no array {unknown[0]!r}; the shard has {', '.join(self.fields)}")
        return names

    def _read(self, name: str, start: int, stop: int) -> np.ndarray:
        return read_samples(self._arrays[name], name, start, stop, self._stored)

    #: Arrays whose absent chunks are zeros by design (see :class:`~mgdata.zarr.store.StoredChunks`);
    #: the episode writer has always stored every chunk.
    sparse: frozenset[str] = frozenset()

    @property
    def arrays(self) -> dict[str, zarr.Array]:
        """The opened zarr arrays by name, for checks that look below the samples (``metagrasp validate``)."""
        return dict(self._arrays)


class ZarrShard(ShardReader):
    """Read one shard: the committed samples [0, count) as episodes, blocks or columns."""

    def __init__(self, path_or_url: str | os.PathLike):
        super().__init__(path_or_url)
        attrs = self._attrs
        self._arrays = open_arrays(self._group, attrs, self.path, allow_missing=self._count == 0)
        self._images = tuple(stored_images(attrs))
        self._stored = StoredChunks(self.path)

    @property
    def fields(self) -> tuple[str, ...]:
        """Names of the arrays, images first."""
        return tuple(array_names(self._attrs["has_depth"], has_post_depth(self._attrs)))

    @property
    def block_size(self) -> int:
        """Samples per shard file: the read size that touches each file once."""
        shards = self._arrays["pre_rgb"].shards if "pre_rgb" in self._arrays else None
        return shards[0] if shards else DEFAULT_BLOCK

    def _index(self, i: int) -> int:
        i = int(i)
        if i < 0:
            i += self._count
        if not 0 <= i < self._count:
            raise IndexError(f"{self.path}: sample {i} is outside [0, {self._count})")
        return i

    def episode(self, i: int) -> Episode:
        """Sample ``i`` as the exact episode that was written."""
        i = self._index(i)
        images = {name: self._read(name, i, i + 1)[0] for name in self._images}
        return Episode.from_meta(parse_meta(self._read(META, i, i + 1)[0], f"{self.path}[{i}]"), images,
                                 where=f"{self.path}[{i}]")

    def block(self, start: int, stop: int, fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Samples [start, stop) as one contiguous read per array (``fields``: which arrays, default all)."""
        names = self._block_names(start, stop, fields)
        return {name: self._read(name, start, stop) if name in self._arrays else self._empty(name) for name in names}

    def _empty(self, name: str) -> np.ndarray:
        """A zero-length array for a shard whose writer died before creating its arrays (count 0)."""
        images = stored_images(self._attrs)
        if name in images:
            return np.zeros((0, *images[name][0]), images[name][1])
        return np.zeros(0, COLUMNS[name]) if name in COLUMNS else np.array([], dtype=np.dtypes.StringDType())

    def iter_episodes(self, block: int | None = None) -> Iterator[Episode]:
        """All episodes in order, read a block at a time (about 2.5x faster than ``episode(i)`` in a loop)."""
        step = block or self.block_size
        for start in range(0, self._count, step):
            data = self.block(start, min(start + step, self._count), (*self._images, META))
            for k, text in enumerate(data[META]):
                images = {name: data[name][k] for name in self._images}
                where = f"{self.path}[{start + k}]"
                yield Episode.from_meta(parse_meta(text, where), images, where=where)

    def column(self, name: str) -> np.ndarray:
        """One per-sample column over [0, count): episode_id, label, u, v, angle_index or angle."""
        if name not in COLUMNS:
            raise DataError(f"{self.path}: {name!r} is not a column; columns are {', '.join(COLUMNS)}")
        if name not in self._columns:
            arr = self.block(0, self._count, (name,))[name]
            arr.flags.writeable = False
            self._columns[name] = arr
        return self._columns[name]

    def labels(self) -> np.ndarray:
        return self.column("label")

    def episode_ids(self) -> np.ndarray:
        return self.column("episode_id")

    def metas(self, start: int = 0, stop: int | None = None) -> list[dict]:
        """The episodes' metadata (no images) for samples [start, stop)."""
        stop = self._count if stop is None else stop
        texts = self.block(start, stop, (META,))[META]
        return [parse_meta(t, f"{self.path}[{start + k}]") for k, t in enumerate(texts)]

    def object_ids(self) -> list[tuple[str, ...]]:
        """Per sample, the ids of the scene's objects (for object-level train/test splits)."""
        return [tuple(o["id"] for o in m["scene"]["objects"]) for m in self.metas()]


def parse_meta(text, where: str) -> dict:
    """One ``meta`` string as the episode's JSON object; DataError where it is not one."""
    try:
        doc = json.loads(str(text))
    except ValueError as e:
        raise DataError(f"{where}: meta is not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise DataError(f"{where}: meta is JSON {type(doc).__name__}, expected an object")
    return doc


class Dataset:
    """Many shards as one sequence: global index i → (shard, local index), shards in the given order."""

    def __init__(self, shards: Sequence[ZarrShard]):
        self.shards = list(shards)
        sizes = {(s.attrs["image_height"], s.attrs["image_width"], s.attrs["has_depth"]) for s in self.shards}
        if len(sizes) > 1:
            raise DataError(f"dataset: shards mix image layouts (height, width, depth): {sorted(sizes)}")
        self._starts = [0]
        for shard in self.shards:
            self._starts.append(self._starts[-1] + len(shard))

    def __len__(self) -> int:
        return self._starts[-1]

    def __getitem__(self, i: int) -> Episode:
        return self.episode(i)

    def locate(self, i: int) -> tuple[int, int]:
        """(shard number, index inside that shard) of global sample ``i``."""
        i = int(i)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"dataset: sample {i} is outside [0, {len(self)})")
        k = bisect.bisect_right(self._starts, i) - 1
        return k, i - self._starts[k]

    def episode(self, i: int) -> Episode:
        k, j = self.locate(i)
        return self.shards[k].episode(j)

    def iter_episodes(self) -> Iterator[Episode]:
        for shard in self.shards:
            yield from shard.iter_episodes()

    def iter_blocks(self, block: int | None = None,
                    fields: Sequence[str] | None = None) -> Iterator[dict[str, np.ndarray]]:
        """Contiguous blocks of at most ``block`` samples (default: each shard's file size), never across shards.

        Each dict also carries ``index``: the global sample indices of its rows.
        """
        for k, shard in enumerate(self.shards):
            step = block or shard.block_size
            for start in range(0, len(shard), step):
                stop = min(start + step, len(shard))
                data = shard.block(start, stop, fields)
                data["index"] = np.arange(self._starts[k] + start, self._starts[k] + stop)
                yield data

    def column(self, name: str) -> np.ndarray:
        """A per-sample column over the whole dataset."""
        parts = [s.column(name) for s in self.shards]
        return np.concatenate(parts) if parts else np.zeros(0, COLUMNS.get(name, "int64"))

    def labels(self) -> np.ndarray:
        return self.column("label")

    def episode_ids(self) -> np.ndarray:
        return self.column("episode_id")

    def object_ids(self) -> list[tuple[str, ...]]:
        return [ids for s in self.shards for ids in s.object_ids()]


def open_dataset(paths: Sequence[str | os.PathLike]) -> Dataset:
    """Open shards (local paths or fsspec URLs: ``file://…``, ``memory://…``, ``s3://…``) as one dataset."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    if not paths:
        raise DataError("dataset: no shard paths given")
    return Dataset([ZarrShard(p) for p in paths])
