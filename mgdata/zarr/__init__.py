"""Zarr v3 shards, the training format: one group per shard, one sample per chunk (docs/DESIGN.md §4).

:mod:`~mgdata.zarr.store` opens a shard and checks its root attributes, :mod:`~mgdata.zarr.episodes`
writes and reads episode shards, :mod:`~mgdata.zarr.augmented` reads materialized augmented shards.
"""

from mgdata.zarr.augmented import AUG_COLUMNS, AUGMENTED_KIND, AugmentedShard, open_shard, shard_kind
from mgdata.zarr.episodes import (COLUMNS, DATASET_SCHEMA, DEFAULT_BLOCK, KIND, Dataset, ShardReader, ZarrShard,
                                  ZarrWriter, open_dataset)
from mgdata.zarr.store import CODECS

__all__ = ["AUG_COLUMNS", "AUGMENTED_KIND", "CODECS", "COLUMNS", "DATASET_SCHEMA", "DEFAULT_BLOCK", "KIND",
           "AugmentedShard", "Dataset", "ShardReader", "ZarrShard", "ZarrWriter", "open_dataset", "open_shard",
           "shard_kind"]
