"""The paper's 22× augmentation: the transform, the lazy view over episode shards, materialized shards."""

from mgdata.augment.shards import (AUG_COLUMNS, AUGMENTED_KIND, AugmentedShard, AugmentedView, EpisodeTable,
                                        landing, materialize, open_shard, read_training, shard_kind)
from mgdata.augment.transform import (AUGMENTED_SCHEMA, DEGREES, VARIANTS, augment, item, matrix, provenance,
                                      variants_sheet)

__all__ = ["AUG_COLUMNS", "AUGMENTED_KIND", "AUGMENTED_SCHEMA", "DEGREES", "VARIANTS", "AugmentedShard",
           "AugmentedView", "EpisodeTable", "augment", "item", "landing", "materialize", "matrix", "open_shard",
           "provenance", "read_training", "shard_kind", "variants_sheet"]
