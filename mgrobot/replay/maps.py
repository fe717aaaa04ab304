"""The affordance maps a recording evaluation keeps beside its MCAP file, keyed by trial.

``FILE.mcap`` holds the trials; ``FILE.maps.npz`` holds, per :func:`trial_key`, the policy's 16
(3, H, W) maps of that trial (float16), for the replay to show next to it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from mgdata.atomic import atomic_path
from mgdata.records import Episode

__all__ = ["load_maps", "maps_path", "save_maps", "trial_key"]


def trial_key(ep: Episode) -> str:
    """A trial's name: evaluation ids restart for each policy, scenario and set (its shard)."""
    return f"{ep.shard}/{ep.episode_id}"


def maps_path(record: str | Path) -> Path:
    """Where a recording evaluation keeps the affordance maps beside its MCAP file."""
    record = Path(record)
    return record.with_name(record.stem + ".maps.npz")


def save_maps(record: str | Path, maps: dict[str, np.ndarray]) -> Path:
    """Write ``maps`` (trial key → maps) beside the recording ``record``."""
    path = maps_path(record)
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, **maps)
    return path


def load_maps(records: Iterable[str | Path]) -> dict[str, np.ndarray]:
    """Trial key → float32 maps, from the maps files beside the recordings that have one."""
    maps = {}
    for record in records:
        path = maps_path(record)
        if path.is_file():
            with np.load(path) as z:
                maps.update({k: z[k].astype(np.float32) for k in z.files})
    return maps
