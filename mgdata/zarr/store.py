"""What every metagrasp Zarr shard shares (docs/DESIGN.md §4): opening the store, the root attributes, the layout.

The episode shard (:mod:`mgdata.zarr.episodes`) and the augmented shard
(:mod:`mgdata.zarr.augmented`) are both one Zarr v3 group with the root attributes of the
``metagrasp.dataset`` schema; this module opens such a group, checks those attributes and
the arrays they promise, and holds the codecs both writers pick from.
"""

from __future__ import annotations

import asyncio
import atexit
import itertools
import os
import re

import numpy as np
import zarr
from zarr.abc.store import RangeByteRequest, SuffixByteRequest
from zarr.codecs import BloscCodec, Crc32cCodec, ShardingCodec, ZstdCodec
from zarr.codecs.sharding import ShardingCodecIndexLocation
from zarr.core.array_spec import ArrayConfig, ArraySpec
from zarr.core.buffer import default_buffer_prototype
from zarr.core.dtype import UInt64
from zarr.core import sync as zarr_sync
from zarr.core.sync import sync
from zarr.registry import get_pipeline_class
from zarr.storage import FsspecStore, LocalStore

from mgdata.errors import DataError, first_line
from mgdata.episode.records import DEPTH_FIELDS, IMAGE_FIELDS
from mgdata.episode.schema import validate

__all__ = ["CODECS", "COLUMNS", "DATASET_SCHEMA", "DEFAULT_BLOCK", "DEPTH_CODEC", "KIND", "META", "StoredChunks",
           "array_names", "check_attrs", "default_name", "error_line", "get_array", "has_checksums", "has_post_depth",
           "image_arrays", "image_codecs", "local_root", "missing_ranges", "open_arrays", "open_group", "open_store",
           "read_samples", "remove_partials", "stored_images", "stored_keys", "unindexed_ranges"]

DATASET_SCHEMA = "metagrasp.dataset"
#: The ``kind`` of an episode shard.
KIND = "episodes"
DEFAULT_BLOCK = 64  # measured: 16 → 64 cuts CPU per sample by 15–20 % (fewer calls per sample) and halves the files
#: Per-sample columns of an episode shard beside the images: name → dtype.
COLUMNS = {"episode_id": "int64", "label": "uint8", "u": "int32", "v": "int32", "angle_index": "int8",
           "angle": "float64"}
#: The array of an episode shard that holds each episode's JSON.
META = "meta"

#: Image compressors, picked by measurement (one core, 224², noise-free renders, per image and
#: sample): blosc-lz4 writes an rgb in ~0.4 ms and reads it in ~0.2 ms at 28 KiB; zstd level 1
#: needs ~30 % more time for 16 KiB. lz4 is the default because reading is the training loop's
#: budget; pick zstd for archives and remote stores. Masks are < 1 KiB either way.
CODECS = {
    "lz4": (BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"),),
    "zstd": (ZstdCodec(level=1),),
}
#: Byte-shuffle + zstd suits smooth float32 depth (~14 KiB per 224² sample against 196 KiB raw).
DEPTH_CODEC = (BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"),)
#: Appended to every image chunk inside the shard file: a flipped byte then fails to decode instead of
#: changing a pixel silently (lz4 and zstd carry no checksum of their own as zarr configures them).
#: Shards written before it have none; they read as before and ``metagrasp validate`` says so.
CHECKSUM = Crc32cCodec()
_ABSENT = 2**64 - 1  # a shard index entry (offset and length) of a chunk that is not stored
_PARTIAL = re.compile(r"\.[0-9a-f]{32}\.partial$")  # LocalStore's temporary files, left by a kill
_SETTLE_S = 10.0  # at exit, how long orphaned chunk reads and writes may take to end before they are cancelled


def _settle_zarr_loop() -> None:
    """Let the chunk tasks a failed zarr call left behind end before zarr stops its event loop at exit.

    zarr gathers one task per chunk; when one fails (a checksum mismatch, a full disk) the call
    raises at once and the others stay queued on zarr's loop. zarr's own exit hook then stops that
    loop under them, and each one left prints "Exception ignored … Event loop is closed" (about
    150 lines after one one-line error). Registered after ``import zarr``, so it runs before zarr's.
    """
    running = zarr_sync.loop[0]
    if running is None or not running.is_running():
        return

    async def drain() -> None:
        rest = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        if rest:
            _, late = await asyncio.wait(rest, timeout=_SETTLE_S)
            for task in late:
                task.cancel()
            if late:
                await asyncio.wait(late, timeout=1.0)

    try:
        sync(drain(), timeout=_SETTLE_S + 2)
    except Exception:  # at exit nothing is left to tell; zarr's hook still stops the loop
        pass


atexit.register(_settle_zarr_loop)


def image_arrays(height: int, width: int, has_depth: bool,
                 post_depth: bool = False) -> dict[str, tuple[tuple[int, ...], str]]:
    """name → (shape of one sample, dtype) of the image arrays of an episode shard (``post_depth``: the
    post view's depth too, only beside ``depth``)."""
    out = {}
    for name in IMAGE_FIELDS:
        out[name] = ((height, width, 3), "uint8") if name.endswith("rgb") else ((height, width), "bool")
    if has_depth:
        out["depth"] = ((height, width), "float32")
        if post_depth:
            out["post_depth"] = ((height, width), "float32")
    return out


def stored_images(attrs: dict) -> dict[str, tuple[tuple[int, ...], str]]:
    """:func:`image_arrays` of the layout an episode shard's root attributes say it has."""
    return image_arrays(attrs["image_height"], attrs["image_width"], attrs["has_depth"], has_post_depth(attrs))


def has_post_depth(attrs: dict) -> bool:
    """Whether an episode shard stores the post view's depth beside the pre-grasp one (its ``arrays``
    list it; shards with depth written before episode v1.5 do not)."""
    return bool(attrs.get("has_depth")) and "post_depth" in attrs.get("arrays", ())


def image_codecs(name: str, codec: str, checksums: bool = True) -> tuple:
    """The compressors of image array ``name`` inside the sharding codec, crc32c last when ``checksums``."""
    base = DEPTH_CODEC if name in DEPTH_FIELDS else CODECS[codec]
    return (*base, CHECKSUM) if checksums else base


def has_checksums(arr: zarr.Array) -> bool:
    """Whether every chunk of ``arr`` carries a crc32c (the sharding codec's own index checksum does not count)."""
    for codec in arr.metadata.codecs:
        if isinstance(codec, Crc32cCodec) or any(isinstance(c, Crc32cCodec) for c in getattr(codec, "codecs", ())):
            return True
    return False


def array_names(has_depth: bool, post_depth: bool = False) -> list[str]:
    """Every array of an episode shard, images first."""
    return [*image_arrays(1, 1, has_depth, post_depth), *COLUMNS, META]


def local_root(location: str | os.PathLike) -> str | None:
    """The folder of a local path or ``file://`` URL; None for other URLs."""
    text = os.fspath(location)
    if text.startswith("file://"):
        return text[len("file://"):]
    return None if "://" in text else text


def default_name(location) -> str:
    """The shard name a path gives when none is set: its last part without ``.zarr``."""
    base = os.fspath(location).rstrip("/").rsplit("/", 1)[-1]
    return base[:-len(".zarr")] if base.endswith(".zarr") else base or "shard"


def open_store(location: str | os.PathLike, read_only: bool):
    """A zarr store for a local path or an fsspec URL; ``file://`` goes to LocalStore for its atomic writes."""
    text = os.fspath(location)
    local = local_root(text)
    if local is not None:
        return LocalStore(local, read_only=read_only)
    from mgdata.files.remote import check_location, storage_options

    check_location(text)  # a bad URL, a missing bucket or a silent endpoint: one line now, not a zarr error later
    try:
        return FsspecStore.from_url(text, storage_options=storage_options(text), read_only=read_only)
    except (ImportError, ValueError) as e:
        raise DataError(f"{text}: cannot open this URL ({e})") from None


def open_group(location, read_only: bool) -> zarr.Group | None:
    """The shard's root group, or None where there is no Zarr node at all."""
    try:
        return zarr.open_group(store=open_store(location, read_only), mode="r" if read_only else "r+", zarr_format=3)
    except FileNotFoundError:
        return None
    except DataError:
        raise
    except Exception as e:  # zarr raises many types for broken metadata (zarr.json = null: TypeError, …)
        raise DataError(f"{location}: not a Zarr v3 group ({type(e).__name__}: {error_line(e)}); "
                        f"expected a metagrasp shard") from None


def error_line(e: BaseException) -> str:
    """The first line of an exception's message (a library's error may span many), cut to 160 characters."""
    return first_line(e)[:160]


def check_attrs(attrs: dict, where: str, kind: str = KIND) -> None:
    """Refuse root attributes that break the dataset schema or belong to another kind of shard."""
    validate(DATASET_SCHEMA, attrs, where)
    if attrs["kind"] != kind:
        what = "an episode shard" if kind == KIND else f"a shard of kind {kind!r}"
        hint = "; open it with mgdata.augment.AugmentedShard" if attrs["kind"] == "augmented" else ""
        raise DataError(f"{where}: kind is {attrs['kind']!r}, expected {kind!r} ({what}){hint}")


def get_array(group: zarr.Group, name: str, where: str) -> zarr.Array | None:
    """The array ``name`` of ``group``; None where there is none, DataError where its metadata is broken."""
    try:
        arr = group[name]
    except KeyError:
        return None
    except Exception as e:  # a zarr.json that is null, cut or not JSON
        raise DataError(f"{where}: array {name!r} has unreadable metadata ({type(e).__name__}: {error_line(e)})") \
            from None
    if not isinstance(arr, zarr.Array):
        raise DataError(f"{where}: {name!r} is a group, expected an array")
    return arr


def open_arrays(group: zarr.Group, attrs: dict, where: str, allow_missing: bool) -> dict[str, zarr.Array]:
    """An episode shard's arrays, checked against the layout its root attributes promise."""
    listed = set(attrs["arrays"])
    images = stored_images(attrs)
    arrays = {}
    for name in array_names(attrs["has_depth"], has_post_depth(attrs)):
        if name not in listed:
            raise DataError(f"{where}: root attribute 'arrays' does not list {name!r}")
        arr = get_array(group, name, where)
        if arr is None:
            if allow_missing:
                continue
            raise DataError(f"{where}: array {name!r} is missing; the shard is incomplete")
        if name in images:
            sample, dtype = images[name]
            if arr.shape[1:] != sample or arr.dtype != np.dtype(dtype):
                raise DataError(f"{where}: array {name!r} is {arr.dtype} {arr.shape[1:]}, expected {dtype} {sample}")
        elif len(arr.shape) != 1:
            raise DataError(f"{where}: array {name!r} has shape {arr.shape}, expected one value per sample")
        if arr.shape[0] < attrs["count"]:
            raise DataError(f"{where}: array {name!r} holds {arr.shape[0]} samples but count is {attrs['count']}")
        arrays[name] = arr
    return arrays


def stored_keys(arr: zarr.Array) -> set[str]:
    """The keys of the chunk (or shard) files the store holds for ``arr``, relative to the array."""
    prefix = f"{arr.path}/" if arr.path else ""

    async def collect() -> list[str]:
        return [key async for key in arr.store.list_prefix(prefix)]

    return {key[len(prefix):] for key in sync(collect())}


def missing_ranges(arr: zarr.Array, keys: set[str], start: int, stop: int) -> list[tuple[int, int]]:
    """Sample ranges inside [start, stop) whose chunk file is absent from ``keys``, merged where adjacent.

    zarr reads an absent chunk as the fill value (an all-black image, label 0), so a reader that
    trusts [0, count) has to look at the store's keys itself.
    """
    step = (arr.shards or arr.chunks)[0]
    lost = np.zeros(max(stop - start, 0), bool)
    for i, key in _files(arr, start, stop):
        if key not in keys:
            lost[max(start, i * step) - start:min(stop, (i + 1) * step) - start] = True
    return _ranges(lost, start)


def _files(arr: zarr.Array, start: int, stop: int) -> list[tuple[int, str]]:
    """(position along the sample axis, key) of every chunk or shard file holding samples [start, stop)."""
    grid = arr.shards or arr.chunks
    step, rest = grid[0], [range(-(-n // c)) for n, c in zip(arr.shape[1:], grid[1:])]
    return [(i, arr.metadata.encode_chunk_key((i, *r))) for i in range(start // step, -(-stop // step))
            for r in itertools.product(*rest)] if stop > start else []


def _ranges(lost: np.ndarray, start: int) -> list[tuple[int, int]]:
    """The runs of True in ``lost`` as [a, b) sample ranges, ``lost[0]`` being sample ``start``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[False], lost, [False]]).astype(np.int8)))
    return [(start + int(a), start + int(b)) for a, b in zip(edges[::2], edges[1::2])]


def unindexed_ranges(arr: zarr.Array, keys: set[str], start: int, stop: int,
                     cache: dict[str, np.ndarray] | None = None) -> list[tuple[int, int]]:
    """Sample ranges inside [start, stop) that a present shard file's own index marks absent, merged.

    A shard file lists the offset of each inner chunk at its end; an entry set to 2**64-1 means
    "not stored", and zarr then reads the fill value although the file is there. ``cache`` (key →
    absent flag per inner chunk along the sample axis) spares a reader reading an index twice.
    A damaged index raises (the same error zarr's read would).
    """
    codec = arr.metadata.codecs[0] if arr.shards else None
    if not isinstance(codec, ShardingCodec):
        return []
    cache = {} if cache is None else cache
    files = [(i, key) for i, key in _files(arr, start, stop) if key in keys]
    todo = [key for _, key in files if key not in cache]
    if todo:
        cache.update(zip(todo, _absent_inner(arr, codec, todo)))
    step, size = arr.shards[0], arr.chunks[0]
    lost = np.zeros(max(stop - start, 0), bool)
    for i, key in files:
        for k in np.flatnonzero(cache[key]):
            lo = i * step + int(k) * size
            lost[max(start, lo) - start:max(min(stop, lo + size) - start, 0)] = True
    return _ranges(lost, start)


def _absent_inner(arr: zarr.Array, codec: ShardingCodec, keys: list[str]) -> list[np.ndarray]:
    """Per shard file, whether each inner chunk along the sample axis has an absent entry in its index."""
    per_shard = tuple(s // c for s, c in zip(arr.shards, arr.chunks))
    spec = ArraySpec(shape=(*per_shard, 2), dtype=UInt64(endianness="little"), fill_value=_ABSENT,
                     config=ArrayConfig(order="C", write_empty_chunks=False), prototype=default_buffer_prototype())
    pipeline = get_pipeline_class().from_codecs(codec.index_codecs)
    size = pipeline.compute_encoded_size(16 * int(np.prod(per_shard)), spec)
    where = RangeByteRequest(0, size) if codec.index_location == ShardingCodecIndexLocation.start \
        else SuffixByteRequest(size)
    prefix = f"{arr.path}/" if arr.path else ""

    async def load() -> list:
        raw = await asyncio.gather(*(arr.store.get(prefix + key, default_buffer_prototype(), byte_range=where)
                                     for key in keys))
        if any(b is None or len(b) != size for b in raw):
            raise ValueError("a shard file is shorter than its index")
        return list(await pipeline.decode([(b, spec) for b in raw]))

    out = []
    for index in sync(load()):
        entries = index.as_numpy_array()[..., 0] == _ABSENT
        out.append(entries.reshape(per_shard[0], -1).any(axis=1))
    return out


class StoredChunks:
    """A reader's view of which chunks exist: chunk files listed once per array on first use, a shard
    file's index read once, and only where a sample read as the fill value (what an absent chunk reads as).

    ``sparse``: arrays whose writer let zarr skip chunks equal to the fill value, so that an absent
    chunk there is data (zeros), not damage.
    """

    def __init__(self, where: str, sparse: frozenset[str] = frozenset()):
        self.where, self.sparse = where, sparse
        self._keys: dict[str, set[str]] = {}
        self._indexes: dict[str, dict[str, np.ndarray]] = {}

    def gaps(self, name: str, arr: zarr.Array, start: int, stop: int) -> list[tuple[int, int]]:
        """Ranges inside [start, stop) whose chunk file is absent."""
        if name in self.sparse:
            return []
        if name not in self._keys:
            self._keys[name] = stored_keys(arr)
        return missing_ranges(arr, self._keys[name], start, stop)

    def unindexed(self, name: str, arr: zarr.Array, start: int, data: np.ndarray) -> list[tuple[int, int]]:
        """Ranges of ``data`` (samples from ``start``, as zarr read them) that their shard file's index marks
        absent. Where one chunk holds a whole sample, only a sample equal to the fill value can be one, so
        an index is read only under such a sample (a blank mask, say), never under a real image."""
        if name in self.sparse or not arr.shards or not len(data):
            return []
        stop = start + len(data)
        if tuple(arr.chunks[1:]) == tuple(arr.shape[1:]):
            blank = np.flatnonzero(~(data != arr.fill_value).reshape(len(data), -1).any(axis=1))
            if not len(blank):
                return []
            start, stop = start + int(blank[0]), start + int(blank[-1]) + 1
        return unindexed_ranges(arr, self._keys[name], start, stop, self._indexes.setdefault(name, {}))


def read_samples(arr: zarr.Array, name: str, start: int, stop: int, stored: StoredChunks) -> np.ndarray:
    """``arr[start:stop]``, refusing absent chunks (files or shard index entries) and turning a decode
    failure into one DataError."""
    what = "a deleted chunk file"
    try:
        gaps = stored.gaps(name, arr, start, stop)
        if not gaps:
            data = arr[start:stop]
            gaps, what = stored.unindexed(name, arr, start, data), "marked absent in its shard file's index"
            if not gaps:
                return data
    except OSError:
        raise
    except Exception as e:  # a checksum mismatch, a cut shard file, bytes the compressor cannot decode
        raise DataError(f"{stored.where}: {name} samples [{start}, {stop}) cannot be decoded "
                        f"({type(e).__name__}: {error_line(e)}); the shard is damaged") from None
    a, b = gaps[0]
    raise DataError(f"{stored.where}: {name} samples [{a}, {b}) are missing from the store ({what}); the shard "
                    f"is damaged, `metagrasp validate` lists every damaged range")


def remove_partials(location: str | os.PathLike) -> None:
    """Delete the temporary files a killed LocalStore write left in a local shard (never a committed file)."""
    root = local_root(location)
    for folder, _, files in os.walk(root) if root else ():
        for name in files:
            if _PARTIAL.search(name):
                os.remove(os.path.join(folder, name))
