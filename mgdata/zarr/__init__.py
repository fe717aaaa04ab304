"""Zarr v3 shards, the training format: one group per shard, one sample per chunk (docs/DESIGN.md §4)."""

from mgdata.zarr.episodes import (COLUMNS, DATASET_SCHEMA, DEFAULT_BLOCK, KIND, Dataset, ShardReader, ZarrShard,
                                  ZarrWriter, open_dataset)

__all__ = ["COLUMNS", "DATASET_SCHEMA", "DEFAULT_BLOCK", "KIND", "Dataset", "ShardReader", "ZarrShard", "ZarrWriter",
           "open_dataset"]
