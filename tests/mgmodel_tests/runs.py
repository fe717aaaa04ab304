"""What the training and predict tests share: tiny synthetic shards, a short run, the one-line check."""

from __future__ import annotations

import json
from pathlib import Path

from helpers import write_shard
from metagrasp.cli import main
from mgdata.episode.synthetic import synthetic_episode

SIZE = 64
FAST = ["--batch", "4", "--predict-episodes", "2", "--no-progress"]


def make_shards(root: Path) -> list[str]:
    """Two shards of 24 episodes over 7 box objects (box-0…box-6)."""
    paths = []
    for k in range(2):
        path = root / f"shard-{k:03d}.zarr"
        write_shard(path, (synthetic_episode(i, seed=3, size=SIZE, traj_len=2, shard=f"shard-{k:03d}")
                           for i in range(24 * k, 24 * (k + 1))), SIZE)
        paths.append(str(path))
    return paths


def train_run(shards, out, *extra) -> int:
    """``metagrasp train`` in this process at test size; its exit code."""
    return main(["train", "--data", *shards, "--out", str(out), *FAST, *extra])


def records(run: Path, kind: str = "train") -> list[dict]:
    """The ``kind`` lines ("train" or "val") of a run's metrics.jsonl."""
    return [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r["kind"] == kind]


def one_line(capsys) -> str:
    """The captured stderr, which must be exactly one ``metagrasp …`` line."""
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("metagrasp "), err
    return err
