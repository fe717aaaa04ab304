"""Zarr v3 shards (episode shards and augmented training sets, docs/DESIGN.md §4) as a registered format.

Validation checks more than the episodes' JSON: every chunk file of every array must be there, and
inside a shard file every chunk its index lists (zarr reads an absent one as zeros: an all-black
image, label 0); every chunk must decode and pass its crc32c where the shard carries them; and the
per-sample columns that samplers and the augmenter read instead of the JSON must agree with it.
An augmented shard is checked as what it is: its columns against its own attributes.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from typing import Callable, Iterator

import numpy as np
import zarr

from mgdata.files import remote
from mgdata.errors import DataError
from mgdata.formats.registry import Format, Migration, WriteOptions, register_format
from mgdata.formats.report import Report, check_angle, count_episode
from mgdata.episode.records import EPISODE_SCHEMA, Episode
from mgdata.episode.schema import CURRENT
from mgdata.zarr import (AUG_COLUMNS, AUGMENTED_KIND, COLUMNS, DATASET_SCHEMA, AugmentedShard, ZarrShard, ZarrWriter,
                         open_dataset)
from mgdata.zarr.episodes import parse_meta
from mgdata.zarr.store import (META, error_line, has_checksums, missing_ranges, open_group, stored_keys,
                               unindexed_ranges)

__all__ = ["ZARR_SHARDS"]


def sniff(path: str) -> bool:
    """Whether ``path`` is a Zarr v3 store (a ``zarr.json`` at its root)."""
    if remote.is_remote(path):
        return remote.exists(remote.join(path, "zarr.json"))
    return os.path.isdir(path) and os.path.exists(os.path.join(path, "zarr.json"))


def read(path: str) -> Iterator[Episode]:
    """Every episode of the shard, in order."""
    return open_dataset([path]).iter_episodes()


def count(path: str) -> int:
    """How many episodes the shard holds, from its attributes."""
    return len(open_dataset([path]))


def write(target: str, episodes: Iterator[Episode], options: WriteOptions) -> int:
    """A new episode shard of ``episodes``; late attributes are added to its root once all are in."""
    first, n = options.first, 0
    size = (first.camera.height, first.camera.width)
    depth = {"has_depth": first.depth is not None, "post_depth": first.post_depth is not None}
    with ZarrWriter(target, image_size=size, attrs={"shard": options.name, **options.attrs}, **depth) as w:
        for ep in episodes:
            w.append(ep)
            n += 1
    extra = options.late()
    if extra:
        with ZarrWriter(target, image_size=size, attrs=extra, **depth):
            pass
    return n


def validate(path: str, report: Report) -> None:
    """Fill ``report`` for the shard at ``path``, episodes or augmented."""
    group = open_group(path, read_only=True)
    if group is None:
        raise DataError(f"{path}: no Zarr store here; expected a metagrasp shard")
    if dict(group.attrs).get("kind") == AUGMENTED_KIND:
        _validate_augmented(path, report)
    else:
        _validate_episodes(path, report)


class _Arrays:
    """Reads a shard's arrays chunk by chunk, recording each absent or undecodable range as damage
    and marking its samples as unknown instead of trusting zarr's fill values."""

    def __init__(self, arrays: dict, count: int, report: Report, sparse: frozenset[str]):
        self.arrays, self.count, self.report = arrays, count, report
        self.lost = {name: np.zeros(count, bool) for name in arrays}
        for name, arr in arrays.items():
            if name not in sparse:
                self._absent(name, arr)
        self.unchecked = [name for name, arr in arrays.items() if arr.ndim > 1 and not has_checksums(arr)]

    def _absent(self, name: str, arr) -> None:
        """Record every absent chunk of ``arr``: a missing chunk file, or an inner chunk its shard file's
        index marks absent (zarr reads either as the fill value), each shard's index read on its own."""

        keys = stored_keys(arr)
        for a, b in missing_ranges(arr, keys, 0, self.count):
            self._damage(name, a, b, "missing (chunk file absent)")
        step = (arr.shards or arr.chunks)[0]
        for start in range(0, self.count, step):
            stop = min(start + step, self.count)
            try:
                gaps = unindexed_ranges(arr, keys, start, stop)
            except OSError:
                raise
            except Exception as e:  # a cut shard file or an index failing its own crc32c
                self._damage(name, start, stop, f"cannot be decoded (shard index: {type(e).__name__}: "
                                                f"{error_line(e)})")
                continue
            for a, b in gaps:
                self._damage(name, a, b, "missing (chunk marked absent in its shard file's index)")

    def _damage(self, name: str, a: int, b: int, what: str) -> None:
        self.lost[name][a:b] = True
        self.report.damaged.append(f"{name} samples [{a}, {b}) {what}")

    def read(self, name: str, start: int, stop: int):
        """Samples [start, stop) of ``name``, None where any of them is lost (already reported)."""
        if self.lost[name][start:stop].any():
            return None
        try:
            return self.arrays[name][start:stop]
        except OSError:
            raise
        except Exception as e:  # checksum mismatch, cut shard file, bytes the codec cannot decode
            self._damage(name, start, stop, f"cannot be decoded ({type(e).__name__}: {error_line(e)})")
            return None

    def column(self, name: str, dtype) -> np.ndarray:
        """The whole column, read one stored chunk at a time so one damaged chunk loses only its samples."""
        arr = self.arrays[name]
        step = (arr.shards or arr.chunks)[0]
        out = np.zeros(self.count, dtype)
        for a in range(0, self.count, step):
            b = min(a + step, self.count)
            values = self.read(name, a, b)
            if values is not None:
                out[a:b] = values
        return out

    def images(self, names, step: int):
        """(start, stop, {name: block or None}) over [0, count): every image chunk decoded once."""
        for start in range(0, self.count, step):
            stop = min(start + step, self.count)
            yield start, stop, {name: self.read(name, start, stop) for name in names}

    def remark(self) -> None:
        if self.unchecked:
            self.report.remarks.append(
                f"no per-chunk checksums on {', '.join(self.unchecked)} (an older shard): a flipped byte in an "
                f"image cannot be found; `metagrasp convert` into a new shard adds them")


def _image_arrays(shard) -> list[str]:
    """The per-sample image arrays a shard holds (rgb, masks, and depth where it has it), in field order."""
    return [name for name in shard.fields if name in shard.arrays and shard.arrays[name].ndim > 1]


def _validate_episodes(path: str, report: Report) -> None:
    shard = ZarrShard(path)
    attrs, n = shard.attrs, len(shard)
    h, w = attrs["image_height"], attrs["image_width"]
    report.kind = "zarr"
    arrays = _Arrays(shard.arrays, n, report, shard.sparse)
    columns = {name: arrays.column(name, dtype) for name, dtype in COLUMNS.items() if name in shard.arrays}
    metas = arrays.column(META, object) if n else []
    images = _image_arrays(shard)
    ids: set[int] = set()
    for start, stop, block in arrays.images(images, shard.block_size):
        for i in range(start, stop):
            known = {name: block[name][i - start] for name in images if block[name] is not None}
            text = None if arrays.lost[META][i] else metas[i]
            _episode_row(report, i, text, known if len(known) == len(images) else None, columns, arrays.lost,
                         (h, w), ids)
    if ids and attrs["next_episode_id"] <= max(ids):
        report.damaged.append(f"next_episode_id {attrs['next_episode_id']} is not above the largest episode id "
                              f"{max(ids)} (a resumed writer would reuse ids)")
    arrays.remark()


def _episode_row(report: Report, i: int, text, images: dict | None, columns: dict, lost: dict,
                 size: tuple[int, int], ids: set) -> None:
    """One sample of an episode shard: its episode rebuilt as a reader does (skipped where one of its
    images is lost: ``images`` None, already reported as damage), then each column against its JSON."""

    where = f"#{i}"
    report.episodes += 1
    meta = None
    if text is not None:
        try:
            meta = parse_meta(text, where)
        except DataError as e:
            report.bad.append(str(e))
    grasp = meta.get("grasp") if isinstance(meta, dict) else None
    if meta is not None and images is not None:
        try:
            ep = Episode.from_meta(meta, images, where=where)
        except DataError as e:
            report.bad.append(str(e))
            grasp = None
        else:
            check_angle(report, where, ep)
    if not isinstance(grasp, dict):  # no usable JSON: the columns alone, by range
        label = columns.get("label")
        report.positives += int(label is not None and not lost["label"][i] and label[i] == 1)
        _column_ranges(report, i, columns, lost, size)
        return
    count_episode(report, meta.get("episode_id"), int(bool(grasp.get("success"))), ids)
    said = {"episode_id": meta.get("episode_id"), "label": int(bool(grasp.get("success"))), "u": grasp.get("u"),
            "v": grasp.get("v"), "angle_index": grasp.get("angle_index"), "angle": grasp.get("angle")}
    wrong = []
    for name, values in columns.items():
        if lost[name][i] or values[i] == said[name]:
            continue
        value = values[i].item()
        if name == "label":
            wrong.append(f"column label is {value} but the episode's grasp.success is "
                         f"{'true' if said['label'] else 'false'}")
        elif name in ("u", "v") and not 0 <= value < (size[1] if name == "u" else size[0]):
            wrong.append(f"column {name} is {value}, outside the {size[1]}x{size[0]} image (the episode says "
                         f"{said[name]})")
        else:
            wrong.append(f"column {name} is {value}, the episode says {said[name]}")
    if wrong:
        report.bad.append(f"{where}: {', '.join(wrong)}")


def _column_ranges(report: Report, i: int, columns: dict, lost: dict, size: tuple[int, int]) -> None:
    h, w = size
    limits = {"label": (0, 1), "u": (0, w - 1), "v": (0, h - 1), "angle_index": (0, 15)}
    wrong = [f"column {name} is {columns[name][i].item()}, outside {lo}..{hi}" for name, (lo, hi) in limits.items()
             if name in columns and not lost[name][i] and not lo <= columns[name][i] <= hi]
    if wrong:
        report.bad.append(f"#{i}: {', '.join(wrong)}")


def _validate_augmented(path: str, report: Report) -> None:
    shard = AugmentedShard(path)
    attrs, n = shard.attrs, len(shard)
    h, w = attrs["image_height"], attrs["image_width"]
    report.kind, report.unit, report.episodes = "augmented zarr", "samples", n
    arrays = _Arrays(shard.arrays, n, report, shard.sparse)
    col = {name: arrays.column(name, dtype) for name, dtype in AUG_COLUMNS.items()}
    for _ in arrays.images(_image_arrays(shard), shard.block_size):
        pass  # decoding is the check: absent, cut or flipped chunks are recorded as damage
    sources, variants, objects = attrs.get("sources", []), attrs.get("variants", []), attrs.get("objects", [])
    sizes = np.array([s.get("count", 0) for s in sources] or [0], np.int64)
    shard_ok = (col["source_shard"] >= 0) & (col["source_shard"] < len(sources))
    variant_ok = (col["variant"] >= 0) & (col["variant"] < len(variants))
    k = np.where(variant_ok, col["variant"], 0)
    flips = np.array([bool(f) for f, _ in variants] or [False])[k]
    degrees = np.array([float(d) for _, d in variants] or [0.0])[k]
    checks = {
        "label": (col["label"] <= 1, "is not 0 or 1"),
        "u": (np.isfinite(col["u"]) & (col["u"] >= -0.5) & (col["u"] < w - 0.5), f"is outside the {w}x{h} image"),
        "v": (np.isfinite(col["v"]) & (col["v"] >= -0.5) & (col["v"] < h - 0.5), f"is outside the {w}x{h} image"),
        "angle": (np.isfinite(col["angle"]) & (col["angle"] >= 0) & (col["angle"] < 2 * math.pi),
                  "is outside [0, 2π)"),
        "source_shard": (shard_ok, f"is not one of the {len(sources)} sources"),
        "source_index": ((col["source_index"] >= 0)
                         & (col["source_index"] < sizes[np.where(shard_ok, col["source_shard"], 0)]),
                         "is outside its source's samples"),
        "variant": (variant_ok, f"is not one of the {len(variants)} variants"),
        "flip": (~variant_ok | (col["flip"] == flips), "does not match its variant"),
        "degrees": (~variant_ok | (col["degrees"] == degrees), "does not match its variant"),
        "object": ((col["object"] >= 0) & (col["object"] < len(objects)), f"is not one of the {len(objects)} objects"),
    }
    wrong: dict[int, list[str]] = {}
    for name, (fine, what) in checks.items():
        for j in np.flatnonzero(~fine & ~arrays.lost[name]):
            wrong.setdefault(int(j), []).append(f"column {name} is {col[name][j].item()}, {what}")
    report.bad += [f"#{j}: {', '.join(wrong[j])}" for j in sorted(wrong)]
    report.positives = int(((col["label"] == 1) & ~arrays.lost["label"]).sum())
    promised = attrs.get("source_samples", 0) * len(variants) - len(attrs.get("skipped_outside", []))
    if promised != n:
        report.damaged.append(f"count is {n} but the attributes promise {promised} samples "
                              f"(source_samples × variants − skipped_outside)")
    arrays.remark()


def _versions(path: str) -> list[tuple[str, str]]:
    """The root's dataset version, then its episodes' (from the first record; current when empty)."""
    group = open_group(path, read_only=True)  # local or a URL, broken metadata a one-line DataError
    if group is None:
        raise DataError(f"{path}: not a readable Zarr v3 group (no Zarr node there)")
    attrs = dict(group.attrs)
    if attrs.get("schema") != DATASET_SCHEMA:
        raise DataError(f"{path}: schema is {attrs.get('schema')!r}, expected {DATASET_SCHEMA!r}")
    episodes = CURRENT[EPISODE_SCHEMA]
    if int(attrs.get("count", 0)) and META in group:
        episodes = str(json.loads(str(group[META][:1][0])).get("schema_version", "?"))
    return [(DATASET_SCHEMA, str(attrs.get("schema_version", "?"))), (EPISODE_SCHEMA, episodes)]


def _rewrite(src: str, dst: str, transform: Callable[[dict], dict], recover: bool = False) -> int:
    """A copy of the shard at ``dst`` with every episode JSON, then the root attributes, passed through
    ``transform`` (the root last: the commit order of a writer). A shard cannot be cut, so ``recover``
    changes nothing."""
    shutil.copytree(src, dst)
    group = zarr.open_group(dst, mode="r+", zarr_format=3)
    attrs = dict(group.attrs)
    count = int(attrs["count"])
    meta = group[META]
    docs = [transform(json.loads(s)) for s in meta[:count]]
    if count:
        meta[:count] = np.array([json.dumps(d) for d in docs], dtype=object)
    new = transform(attrs)
    ids = group["episode_id"][:count]
    new["next_episode_id"] = int(ids.max()) + 1 if count else 0
    group.attrs.update(new)
    return count


ZARR_SHARDS = register_format(Format("zarr", sniff, read=read, write=write, validate=validate, count=count,
                                     migrate=Migration("Zarr shards", _versions, _rewrite), folder=True))
