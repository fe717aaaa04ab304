"""MetaGrasp recording formats: schemas, episodes, MCAP logs, Zarr shards and the tools around them.

Imports neither torch nor sapien; the torch Dataset lives in :mod:`mgmodel.loader`. Where each
concern lives: docs/DESIGN.md §2. The names below are the public API; each is imported on first
use (PEP 562), so ``import mgdata.errors`` stays as light as the CLI's data verbs need.

    import mgdata
    for episode in mgdata.iter_episodes("data/"):  # a collection folder, a shard or an MCAP file
        print(episode.episode_id, episode.label)
"""

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "open_dataset": "mgdata.datasets.dataset", "iter_episodes": "mgdata.datasets.dataset",
    "read_collection": "mgdata.datasets.dataset", "expand_inputs": "mgdata.datasets.dataset",
    "write_episodes": "mgdata.formats", "validate_path": "mgdata.verbs.validate",
    "migrate_path": "mgdata.migrate", "export_lerobot": "mgdata.export", "read_mcap": "mgdata.mcap",
    "McapWriter": "mgdata.mcap", "ZarrWriter": "mgdata.zarr", "Episode": "mgdata.episode.records",
    "TrainingSample": "mgdata.episode.records", "DataError": "mgdata.errors",
}

__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'mgdata' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
