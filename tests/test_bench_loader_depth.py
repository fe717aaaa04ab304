"""``tools/bench_loader.py --input rgbd``: the loaders timed reading depth, on synthetic episodes whose
two views each carry a holed depth image (mgdata.episode.synthetic_depth)."""

from __future__ import annotations

import json

import pytest

from helpers import REPO, run_python


@pytest.mark.slow
def test_bench_loader_times_the_loaders_reading_depth(tmp_path):
    result = tmp_path / "loader.json"
    run_python(REPO / "tools" / "bench_loader.py", "--n", 4, "--items", 160, "--reps", 1, "--baseline", 16,
               "--workers", 0, "--write-workers", 1, "--input", "rgbd", "--json", result, check=0, timeout=240)
    r = json.loads(result.read_text())
    kinds = {f"{kind}-rgbd/{layout}/w0" for kind in ("lazy", "zarr") for layout in ("full", "compact")}
    assert set(r["loader"]) == kinds
    assert all(v["samples_per_s"] > 0 for v in r["loader"].values())
    assert r["stages_ms"]["depth (read, augment, fill, align)"] > 0
