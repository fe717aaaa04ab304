"""mgdata's public API: every name in ``__all__`` resolves, lazily, and a collection folder is one dataset."""

from __future__ import annotations

import json

import pytest

import mgdata
from helpers import run_python, write_log, write_shard
from mgdata.episode.synthetic import synthetic_episode


def test_every_exported_name_resolves_and_importing_mgdata_loads_no_format_library():
    assert all(getattr(mgdata, name) is not None for name in mgdata.__all__)
    out = run_python("-c", "import sys, mgdata; print(sorted({'zarr', 'mcap', 'cv2'} & set(sys.modules)))", check=0)
    assert out.stdout.strip() == "[]"


def test_open_dataset_and_iter_episodes_take_a_collection_folder_shards_and_logs(tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    episodes = []
    for w in range(2):
        eps = [synthetic_episode(w * 3 + i, seed=w, size=32, shard=f"shard-{w:03d}") for i in range(3)]
        write_shard(root / f"shard-{w:03d}.zarr", eps, size=32)
        write_log(root / f"shard-{w:03d}.part-000.mcap", eps)
        episodes += eps
    (root / "collect.json").write_text(json.dumps({
        "software_version": "0.1.0", "config": {"workers": 2, "samples": 6},
        "sessions": [{"started": "2026-01-01T00:00:00+00:00", "episodes": 6}]}))
    ids = [e.episode_id for e in episodes]
    assert len(mgdata.open_dataset(root)) == 6
    assert [e.episode_id for e in mgdata.iter_episodes(root)] == ids
    assert [e.episode_id for e in mgdata.iter_episodes([root / "shard-001.zarr", root / "shard-000.part-000.mcap"])
            ] == ids[3:] + ids[:3]
    (root / "shard-001.zarr" / "zarr.json").unlink()
    with pytest.raises(mgdata.DataError, match="shard-001.zarr"):
        mgdata.open_dataset(str(root))
