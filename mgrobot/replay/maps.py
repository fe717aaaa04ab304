"""The affordance maps a recording evaluation keeps beside its MCAP file, keyed by trial.

``FILE.mcap`` holds the trials; ``FILE.maps.npz`` holds, per :func:`trial_key`, the policy's 16
(3, H, W) maps of that trial (float16), for the replay to show next to it.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path
from typing import Iterable

import numpy as np

from mgdata.files.atomic import atomic_path
from mgdata.errors import DataError, first_line
from mgdata.episode.records import Episode

__all__ = ["check_maps", "load_maps", "maps_path", "save_maps", "trial_key"]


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
    """Trial key → float32 maps, from the maps files beside the recordings that have one.

    A maps file that is no NumPy archive, is cut short, holds pickled objects (never unpickled) or maps
    of another shape than (n, 3, H, W) numbers is a :class:`DataError` naming it and the fix."""
    maps = {}
    for record in records:
        path = maps_path(record)
        if path.is_file():
            maps.update(_read(path))
    return maps


def check_maps(path: str | Path, key: str, maps: np.ndarray, image_shape: tuple[int, int]) -> None:
    """Refuse maps that do not cover their trial's ``image_shape`` (H, W) camera image pixel for pixel."""
    if tuple(maps.shape[2:]) != tuple(image_shape):
        raise DataError(f"{path}: the maps of trial {key} are {maps.shape[3]}x{maps.shape[2]}, its camera image "
                        f"{image_shape[1]}x{image_shape[0]}; {_FIX}")


_FIX = "move the maps file away (the trials replay without maps) or record the evaluation again"


def _read(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise DataError(f"{path}: one array, not a maps archive (.npz of trial → maps); {_FIX}")
            out = {k: z[k] for k in z.files}
    except DataError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:  # pickles are never unpickled
        raise DataError(f"{path}: not a readable maps archive (.npz of trial → maps: {first_line(e)}); {_FIX}") \
            from None
    for key, a in out.items():
        if a.ndim != 4 or a.shape[1] != 3 or not (np.issubdtype(a.dtype, np.floating) or
                                                   np.issubdtype(a.dtype, np.integer)):
            raise DataError(f"{path}: trial {key}: maps of shape {a.shape} and type {a.dtype}, expected "
                            f"(angles, 3, H, W) numbers; {_FIX}")
        out[key] = a.astype(np.float32)
    return out
