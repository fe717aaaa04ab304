"""collect's up-front disk check against real disks and real collections: a randomized collection (the default)
too big for a small tmpfs is refused before any worker starts, and the estimate stays above what a real
collection takes without being far above it."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from helpers import cli, mounted_tmpfs
from mgdata.errors import DataError
from mgrobot.collect import CollectConfig, check_resources
from mgrobot.collect.resources import episode_bytes

SAMPLES = 20  # at 224² behind the realistic sensor: ≈ 15.7 MB by the estimate, ≈ 12.5 MB measured; ideal grey: ≈ 0.8 MB


@pytest.fixture
def small_disk(tmp_path):
    """A 6 MiB tmpfs: room for an ideal grey collection of SAMPLES episodes, not for the default one."""
    yield from mounted_tmpfs(tmp_path / "small", "6m")


def test_a_randomized_collection_too_big_for_the_disk_is_refused_up_front(small_disk):
    """Before: 29.2 kB per episode whatever the scene, so 20 randomized episodes (≈ 9 MB) looked like 0.6 MB."""
    out = small_disk / "c"
    with pytest.raises(DataError, match=rf"^samples: {SAMPLES} episodes at 224² need ≈ 15\.7 MB more on disk, "
                                        r"6\.\d MB is free .*\(≈ 783\.6 kB per episode, randomized scenes, "
                                        r"realistic sensor\)"):
        check_resources(CollectConfig(samples=SAMPLES, out=str(out)))
    with pytest.raises(DataError, match=r"≈ 558\.8 kB per episode, randomized scenes, ideal sensor"):
        check_resources(CollectConfig(samples=SAMPLES, sensor="ideal", out=str(out)))
    grey = check_resources(CollectConfig(samples=SAMPLES, randomize="none", sensor="ideal", out=str(out)))
    assert grey == []  # 0.8 MB of 6 MB: neither refused nor warned about
    started = time.perf_counter()
    proc = cli("collect", "--out", out, "--samples", SAMPLES)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stdout + proc.stderr
    assert re.match(rf"^metagrasp collect: error: --samples: {SAMPLES} episodes at 224² need ≈ 15\.7 MB", lines[0])
    assert time.perf_counter() - started < 60 and list(small_disk.iterdir()) == []  # no worker ran, nothing left


def _disk_use(folder: Path) -> int:
    """Bytes the file system gives ``folder``'s files (``du``'s count: whole blocks)."""
    return sum(p.stat().st_blocks * 512 for p in folder.rglob("*") if p.is_file())


@pytest.mark.slow
@pytest.mark.parametrize("sensor", ["realistic", "ideal"])
@pytest.mark.parametrize("randomize", ["standard", "none"])
def test_the_estimate_is_above_a_real_collection_and_not_far_above(tmp_path, randomize, sensor):
    n, size = 16, 96
    out = tmp_path / "c"
    cli("collect", "--out", out, "--samples", n, "--image-size", size, "--randomize", randomize, "--sensor", sensor,
        "--workers", 1, check=0)
    used = _disk_use(out) / n
    estimate = episode_bytes(size, randomized=randomize != "none", sensor=sensor)
    assert used < estimate < 2.5 * used, (used, estimate)
