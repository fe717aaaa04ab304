"""Grasp episodes as a LeRobot v3.0 dataset folder, and back (docs/DESIGN.md §4).

The mapping, one LeRobot episode of one frame per grasp episode (a grasp is one decision: an
observation, an action, an outcome):

==================================  =======================  =============================================
LeRobot feature                     dtype, shape             from the grasp episode
==================================  =======================  =============================================
``observation.images.pre_rgb``      image (H, W, 3) PNG      ``pre_rgb``, the view the grasp was chosen on
``observation.images.pre_mask``     image (H, W, 3) PNG      ``pre_mask``, 0/255 in all three channels
``observation.images.post_rgb``     image (H, W, 3) PNG      ``post_rgb`` (the outcome: leave it out of a
``observation.images.post_mask``    image (H, W, 3) PNG      ``post_mask``  policy's inputs)
``action``                          float32 (9,)             u, v, angle_index, angle, width, world x y z,
                                                             approach_height
``next.reward``                     float32 (1,)             the label: 1.0 success, 0.0 failure
``next.success``, ``next.done``     bool (1,)                the label; always True (the episode ends)
``metagrasp.episode_id``            int64 (1,)               the source episode id
``metagrasp.episode``               string (1,)              the whole episode record as JSON (schema
                                                             ``metagrasp.grasp_episode``: scene, camera,
                                                             grasp, trajectory)
``timestamp``, ``frame_index``…     LeRobot's own            0.0, 0, the running episode and frame index,
                                                             the task's index
==================================  =======================  =============================================

The task text is "grasp the object" (one object in the scene) or "grasp an object from the pile".
Depth, which the collector does not record, is not exported. PNG is lossless, so the images,
the record and the label read back bit-exact (:func:`read_lerobot`).

The files follow what LeRobot 0.4.4 (``lerobot-dataset``) writes: ``data/chunk-CCC/file-FFF.parquet``
(a new file past ``data_files_size_in_mb``, a new chunk every ``chunks_size`` files) with the
Hugging Face feature metadata, ``meta/info.json``, ``meta/tasks.parquet`` (task text as the index),
``meta/episodes/chunk-000/file-000.parquet`` (one row per episode: its tasks, length, files, frame
range and per-episode ``stats/…`` columns) and ``meta/stats.json`` (the episodes' stats aggregated
as LeRobot's ``aggregate_stats`` does). One difference: LeRobot squares uint8 pixels when it
computes an image's standard deviation, which wraps and mostly gives 0; the std here is the true
one. ``meta/metagrasp.json`` records the sources and this mapping's version; LeRobot ignores it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mgdata import __version__
from mgdata.files.atomic import atomic_path
from mgdata.errors import DataError
from mgdata.episode.records import Episode

__all__ = ["ACTION_NAMES", "CODEBASE_VERSION", "IMAGE_FEATURES", "LeRobotExport", "RECORD_FEATURE", "TASKS",
           "export_lerobot", "features", "read_lerobot"]

CODEBASE_VERSION = "v3.0"
MAPPING_VERSION = "1.0"
FPS = 1  # one frame per episode: the rate only spaces frames that do not exist
CHUNKS_SIZE = 1000  # LeRobot's defaults (ledataset.datasets.utils)
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
IMAGE_FEATURES = {"observation.images.pre_rgb": "pre_rgb", "observation.images.pre_mask": "pre_mask",
                  "observation.images.post_rgb": "post_rgb", "observation.images.post_mask": "post_mask"}
ACTION_NAMES = ("u", "v", "angle_index", "angle", "width", "x", "y", "z", "approach_height")
RECORD_FEATURE = "metagrasp.episode"
TASKS = ("grasp the object", "grasp an object from the pile")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES and its 5,000 histogram bins
QUANTILE_BINS = 5000
_DEFAULT_FEATURES = {name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in (
    ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
    ("task_index", "int64"))}
_BATCH = 64  # episodes per parquet row group


def features(height: int, width: int) -> dict:
    """The LeRobot feature dictionary (``info.json``'s ``features``) for ``height`` × ``width`` images."""
    image = {"dtype": "image", "shape": [height, width, 3], "names": ["height", "width", "channels"]}
    one = {"shape": [1], "names": None}
    return {**{key: dict(image) for key in IMAGE_FEATURES},
            "action": {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": list(ACTION_NAMES)},
            "next.reward": {"dtype": "float32", **one}, "next.success": {"dtype": "bool", **one},
            "next.done": {"dtype": "bool", **one}, "metagrasp.episode_id": {"dtype": "int64", **one},
            RECORD_FEATURE: {"dtype": "string", **one}, **{k: dict(v) for k, v in _DEFAULT_FEATURES.items()}}


@dataclass
class LeRobotExport:
    """What :func:`export_lerobot` wrote."""

    path: str
    episodes: int
    frames: int
    data_files: int
    nbytes: int
    tasks: list[str] = field(default_factory=list)


def _hf_features(feats: dict) -> dict:
    """The Hugging Face ``datasets`` feature JSON LeRobot's writer stores in each data file's schema."""
    out = {}
    for key, ft in feats.items():
        if ft["dtype"] == "image":
            out[key] = {"_type": "Image"}
        elif ft["shape"] == [1]:
            out[key] = {"dtype": ft["dtype"], "_type": "Value"}
        else:
            out[key] = {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0], "_type": "List"}
    return out


def _arrow_schema(feats: dict):
    import pyarrow as pa

    kinds = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_(), "string": pa.string()}
    cols = []
    for key, ft in feats.items():
        if ft["dtype"] == "image":
            cols.append((key, pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
        elif ft["shape"] == [1]:
            cols.append((key, kinds[ft["dtype"]]))
        else:
            cols.append((key, pa.list_(kinds[ft["dtype"]], ft["shape"][0])))
    meta = {"huggingface": json.dumps({"info": {"features": _hf_features(feats)}})}
    return pa.schema(cols, metadata=meta)


def _png(rgb: np.ndarray, level: int, grey: bool = False) -> bytes:
    """Lossless PNG of an RGB image (``grey``: its three channels are equal, so no channel swap is needed)."""
    import cv2

    bgr = rgb if grey else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:
        raise DataError("PNG encoding failed")
    return buf.tobytes()


def _quantiles(counts: np.ndarray, edges: np.ndarray, values: np.ndarray, n: float) -> list[float]:
    """LeRobot's ``RunningQuantileStats._compute_single_quantile`` for each of :data:`QUANTILES`: each
    interpolated in its bin of the histogram."""
    hist, _ = np.histogram(values.astype(np.float64), bins=edges, weights=counts[values])
    cumsum = np.cumsum(hist)
    out = []
    for q in QUANTILES:
        target = q * n
        idx = int(np.searchsorted(cumsum, target))
        if idx == 0:
            out.append(float(edges[0]))
        elif idx >= len(cumsum):
            out.append(float(edges[-1]))
        else:
            before = cumsum[idx - 1]
            inside = cumsum[idx] - before
            out.append(float(edges[idx]) if inside == 0 else
                       float(edges[idx] + (target - before) / inside * (edges[idx + 1] - edges[idx])))
    return out


_LEVELS = np.arange(256, dtype=np.float64)


def _channel_stats(counts: np.ndarray) -> list[float]:
    """min, max, mean, std and the quantiles of one uint8 channel from its 256 value counts, as LeRobot's
    histogram estimates them (binning the values present, weighted by their counts, gives the histogram
    of every pixel at a fraction of the cost)."""
    n = counts.sum()
    values = np.nonzero(counts)[0]
    lo, hi = float(values[0]), float(values[-1])
    mean = float(counts @ _LEVELS / n)
    std = float(np.sqrt(max(0.0, counts @ (_LEVELS ** 2) / n - mean ** 2)))
    edges = np.linspace(lo - 1e-10, hi + 1e-10, QUANTILE_BINS + 1)
    return [lo, hi, mean, std] + _quantiles(counts, edges, values, n)


_QKEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)


def _image_stats(rgb: np.ndarray, grey: bool = False) -> dict:
    """One image's LeRobot stats: per channel, in [0, 1], shaped (3, 1, 1); count 1.

    LeRobot downsamples an image of 300 px or more by an integer stride before it computes them.
    ``grey``: the three channels are equal, so one is counted.
    """
    h, w = rgb.shape[:2]
    if max(h, w) >= 300:
        step = int(w / 150) if w > h else int(h / 150)
        rgb = rgb[::step, ::step]
    if grey:
        counts = np.bincount(rgb[..., 0].reshape(-1), minlength=256).astype(np.float64)
        rows = [_channel_stats(counts)] * 3
    else:
        rows = [_channel_stats(np.bincount(rgb[..., c].reshape(-1), minlength=256).astype(np.float64))
                for c in range(3)]
    table = np.array(rows).T / 255.0  # (9 stats, 3 channels)
    out = {name: table[i].reshape(3, 1, 1) for i, name in enumerate(("min", "max", "mean", "std") + _QKEYS)}
    return {"min": out["min"], "max": out["max"], "mean": out["mean"], "std": out["std"],
            "count": np.array([1]), **{q: out[q] for q in _QKEYS}}


def _value_stats(value: np.ndarray) -> dict:
    """The stats LeRobot computes for one frame of a vector feature (too few rows for quantiles: the mean)."""
    rows = value.reshape(1, -1)
    mean = np.mean(rows, axis=0)
    return {"min": np.min(rows, axis=0), "max": np.max(rows, axis=0), "mean": mean, "std": np.std(rows, axis=0),
            "count": np.array([1]), **{q: mean.copy() for q in _QKEYS}}


def _aggregate(per_episode: list[dict]) -> dict:
    """LeRobot's ``aggregate_stats`` over every episode at once: count-weighted means and quantiles, pooled std."""
    out = {}
    for key in per_episode[0]:
        stats = [s[key] for s in per_episode]
        means = np.stack([s["mean"] for s in stats])
        variances = np.stack([s["std"] ** 2 for s in stats])
        counts = np.stack([s["count"] for s in stats])
        total = counts.sum(axis=0)
        while counts.ndim < means.ndim:
            counts = np.expand_dims(counts, axis=-1)
        mean = (means * counts).sum(axis=0) / total
        variance = ((variances + (means - mean) ** 2) * counts).sum(axis=0) / total
        agg = {"min": np.min(np.stack([s["min"] for s in stats]), axis=0),
               "max": np.max(np.stack([s["max"] for s in stats]), axis=0),
               "mean": mean, "std": np.sqrt(variance), "count": total}
        for q in _QKEYS:
            agg[q] = (np.stack([s[q] for s in stats]) * counts).sum(axis=0) / total
        out[key] = agg
    return out


def _jsonable(stats: dict) -> dict:
    return {k: {s: v.tolist() for s, v in d.items()} for k, d in stats.items()}


def _write_json(path: Path, doc) -> None:
    """JSON as LeRobot writes it (4-space indent, UTF-8 kept)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=4, ensure_ascii=False))


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes LeRobot's task frame: ``task_index`` with the task text as index."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {  # the layout pandas 3.1 (what lerobot-dataset 0.4.4 installs) writes for that frame
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "str",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "object", "numpy_type": "str",
                     "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "3.1.2"}
    schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.large_string())],
                       metadata={"pandas": json.dumps(pandas_meta)})
    table = pa.table({"task_index": list(range(len(tasks))), "__index_level_0__": tasks}, schema=schema)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")


class _Writer:
    """Frames into rolling data files; per-episode rows and stats kept for the metadata written at the end."""

    def __init__(self, root: Path, height: int, width: int, png_level: int, data_file_mb: float):
        self.root, self.height, self.width, self.png_level = root, height, width, png_level
        self.feats = features(height, width)
        self.schema = _arrow_schema(self.feats)
        self.limit = data_file_mb * 2 ** 20
        self.chunk = self.file = 0
        self.files = 0
        self.writer = None
        self.file_bytes = 0
        self.rows: list[dict] = []
        self.episodes: list[dict] = []
        self.stats: list[dict] = []
        self.tasks: list[str] = []

    def add(self, ep: Episode) -> None:
        if (ep.camera.height, ep.camera.width) != (self.height, self.width):
            raise DataError(f"episode {ep.episode_id}: images are {ep.camera.width}x{ep.camera.height}, the earlier "
                            f"ones {self.width}x{self.height}; a LeRobot dataset has one image shape per feature")
        index = len(self.episodes)
        task = TASKS[len(ep.objects) > 1]
        if task not in self.tasks:
            self.tasks.append(task)
        g = ep.grasp
        row, stats = {}, {}
        for key, name in IMAGE_FEATURES.items():
            img = getattr(ep, name)
            grey = img.ndim == 2
            if grey:
                img = np.repeat((img.view(np.uint8) * np.uint8(255))[..., None], 3, axis=2)
            data = _png(img, self.png_level, grey)
            self.file_bytes += len(data)
            row[key] = {"bytes": data, "path": "frame-000000.png"}
            stats[key] = _image_stats(img, grey)
        action = np.array([g.u, g.v, g.angle_index, g.angle, g.width, *g.world_point, g.approach_height], np.float32)
        values = {"action": action, "next.reward": np.array([float(g.success)], np.float32),
                  "next.success": np.array([g.success]), "next.done": np.array([True]),
                  "metagrasp.episode_id": np.array([ep.episode_id], np.int64)}
        record = json.dumps(ep.meta(), separators=(",", ":"))
        self.file_bytes += len(record) + 64
        defaults = {"timestamp": np.array([0.0], np.float32), "frame_index": np.array([0], np.int64),
                    "episode_index": np.array([index], np.int64), "index": np.array([index], np.int64),
                    "task_index": np.array([self.tasks.index(task)], np.int64)}
        for key, value in {**values, **defaults}.items():
            row[key] = value.tolist() if key == "action" else value.item()
            stats[key] = _value_stats(value)
        row[RECORD_FEATURE] = record
        self.rows.append({k: row[k] for k in self.feats})
        self.stats.append(stats)
        self.episodes.append({"episode_index": index, "tasks": [task], "length": 1, "data/chunk_index": self.chunk,
                              "data/file_index": self.file, "dataset_from_index": index, "dataset_to_index": index + 1})
        if len(self.rows) >= _BATCH:
            self._flush()

    def _flush(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.rows:
            return
        if self.writer is None:
            path = self.root / DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(path, schema=self.schema, compression="snappy", use_dictionary=True)
            self.files += 1
        self.writer.write_table(pa.Table.from_pylist(self.rows, schema=self.schema))
        self.rows = []
        if self.file_bytes >= self.limit:  # the next episode starts a new file, as LeRobot's size rule does
            self.writer.close()
            self.writer, self.file_bytes = None, 0
            self.file += 1
            if self.file == CHUNKS_SIZE:
                self.chunk, self.file = self.chunk + 1, 0

    def close(self, sources: list[str]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        self._flush()
        if self.writer is not None:
            self.writer.close()
        n = len(self.episodes)
        columns: dict[str, list] = {}
        for meta, stats in zip(self.episodes, self.stats):
            flat = {**meta, **{f"stats/{k}/{s}": v.tolist() for k, d in stats.items() for s, v in d.items()},
                    "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            for key, value in flat.items():
                columns.setdefault(key, []).append(value)
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pydict(columns), path, compression="snappy", use_dictionary=True)
        _write_tasks(self.root / "meta" / "tasks.parquet", self.tasks)
        _write_json(self.root / "meta" / "stats.json", _jsonable(_aggregate(self.stats)))
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": None, "total_episodes": n, "total_frames": n,
                "total_tasks": len(self.tasks), "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB,
                "video_files_size_in_mb": VIDEO_FILE_MB, "fps": FPS, "splits": {"train": f"0:{n}"},
                "data_path": DATA_PATH, "video_path": None, "features": self.feats}
        _write_json(self.root / "meta" / "info.json", info)
        _write_json(self.root / "meta" / "metagrasp.json",
                    {"software_version": __version__, "mapping_version": MAPPING_VERSION, "sources": sources,
                     "episodes": n, "record_feature": RECORD_FEATURE, "depth": "not exported"})


def export_lerobot(episodes: Iterable[Episode], dst: str | os.PathLike, *, sources: list[str] | None = None,
                   png_level: int = 1, data_file_mb: float = DATA_FILE_MB) -> LeRobotExport:
    """Write ``episodes`` as a new LeRobot v3.0 dataset folder ``dst``; returns what was written.

    The folder is written under a temporary name beside ``dst`` and renamed when complete, so a
    killed export leaves no ``dst`` that looks like a dataset (the next run removes the temporary).
    Whether an existing ``dst`` may be replaced is the caller's decision (:func:`mgdata.files.outputs.claim_output`).
    ``png_level``: zlib level 0–9 of the PNGs (1 is LeRobot's own choice: fast, lossless like any level).
    """
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise DataError("export lerobot needs pyarrow: pip install 'metagrasp[lerobot]'") from None
    it = iter(episodes)
    first = next(it, None)
    if first is None:
        raise DataError("no episodes to export")
    with atomic_path(dst) as tmp:
        tmp.mkdir()
        w = _Writer(tmp, first.camera.height, first.camera.width, png_level, data_file_mb)
        w.add(first)
        for ep in it:
            w.add(ep)
        w.close(list(sources or []))
        nbytes = sum(f.stat().st_size for f in tmp.rglob("*") if f.is_file())
        return LeRobotExport(os.fspath(dst), len(w.episodes), len(w.episodes), w.files, nbytes, list(w.tasks))


def read_lerobot(root: str | os.PathLike) -> Iterator[Episode]:
    """The grasp episodes of a dataset :func:`export_lerobot` wrote, in order (the round trip back).

    Rebuilt from each frame's episode record and its four PNGs; a LeRobot dataset without the
    ``metagrasp.episode`` feature was not made from grasp episodes and is refused.
    """
    import cv2
    import pyarrow.parquet as pq

    root = Path(root)
    try:
        info = json.loads((root / "meta" / "info.json").read_text())
    except (OSError, ValueError) as e:
        raise DataError(f"{root}: not a LeRobot dataset (meta/info.json: {type(e).__name__}: {e})") from None
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise DataError(f"{root}: LeRobot dataset {info.get('codebase_version')!r}, only {CODEBASE_VERSION} is read")
    if RECORD_FEATURE not in info.get("features", {}):
        raise DataError(f"{root}: has no {RECORD_FEATURE} feature, so it was not exported from grasp episodes")
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DataError(f"{root}: no data/chunk-*/file-*.parquet")
    columns = [RECORD_FEATURE, *IMAGE_FEATURES]
    for path in files:
        for batch in pq.ParquetFile(path).iter_batches(batch_size=_BATCH, columns=columns):
            for row in batch.to_pylist():
                meta = json.loads(row[RECORD_FEATURE])
                meta["images"] = {**meta["images"], "has_depth": False}
                images = {}
                for key, name in IMAGE_FEATURES.items():
                    img = cv2.imdecode(np.frombuffer(row[key]["bytes"], np.uint8), cv2.IMREAD_COLOR)
                    if img is None:
                        raise DataError(f"{path}: episode {meta.get('episode_id')}: {key} is not a readable PNG")
                    img = img[..., ::-1]
                    images[name] = img[..., 0] > 127 if name.endswith("mask") else np.ascontiguousarray(img)
                yield Episode.from_meta(meta, images, where=f"{path} episode {meta.get('episode_id')}")
