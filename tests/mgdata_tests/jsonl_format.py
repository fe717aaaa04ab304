"""A toy recording format, one JSON line per episode with its images as base64 .npy: the plug-in of
docs/extending.md, registered by importing this module (tests/mgdata_tests/test_format_plugin.py)."""

from __future__ import annotations

import base64
import io
import json

import numpy as np

from mgdata.formats import Format, Migration, register_format
from mgdata.episode.records import DEPTH_FIELDS, EPISODE_SCHEMA, IMAGE_FIELDS, Episode

HEADER = '{"jsonl_episodes": 1}'


def _array(a: np.ndarray) -> str:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return base64.b64encode(buf.getvalue()).decode()


def sniff(path: str) -> bool:
    try:
        with open(path, encoding="utf-8") as f:
            return f.readline().strip() == HEADER
    except (OSError, UnicodeDecodeError):
        return False


def read(path: str):
    with open(path, encoding="utf-8") as f:
        next(f)
        for n, line in enumerate(f):
            row = json.loads(line)
            images = {k: np.load(io.BytesIO(base64.b64decode(v))) for k, v in row["images"].items()}
            yield Episode.from_meta(row["meta"], images, where=f"{path}: line {n + 2}")


def write(target: str, episodes, options) -> int:
    n = 0
    with open(target, "w", encoding="utf-8") as f:
        f.write(HEADER + "\n")
        for ep in episodes:
            images = {k: getattr(ep, k) for k in IMAGE_FIELDS}
            images.update({k: getattr(ep, k) for k in DEPTH_FIELDS if getattr(ep, k) is not None})
            f.write(json.dumps({"meta": ep.meta(), "images": {k: _array(v) for k, v in images.items()}}) + "\n")
            n += 1
    return n


def versions(path: str) -> list[tuple[str, str]]:
    with open(path, encoding="utf-8") as f:
        next(f)
        first = f.readline()
    return [(EPISODE_SCHEMA, json.loads(first)["meta"]["schema_version"] if first else "?")]


def rewrite(src: str, dst: str, transform, recover: bool) -> int:
    n = 0
    with open(src, encoding="utf-8") as f, open(dst, "w", encoding="utf-8") as out:
        out.write(next(f))
        for line in f:
            row = json.loads(line)
            out.write(json.dumps({**row, "meta": transform(row["meta"])}) + "\n")
            n += 1
    return n


JSONL = register_format(Format("jsonl", sniff, read=read, write=write, suffix=".jsonl",
                               migrate=Migration("JSON-lines logs", versions, rewrite)))
