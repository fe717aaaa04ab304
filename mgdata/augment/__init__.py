"""The paper's 22× augmentation (docs/DESIGN.md §4).

:mod:`~mgdata.augment.transform` is the geometry of one variant, :mod:`~mgdata.augment.view` the
lazy view over episode shards, :mod:`~mgdata.augment.write` materializes it into an augmented
shard (read by :mod:`mgdata.zarr.augmented`), :mod:`~mgdata.augment.sheet` draws the variants.
"""

from mgdata.augment.sheet import overlay, variants_sheet
from mgdata.augment.transform import DEGREES, FLIP_VARIANTS, VARIANTS, augment, augment_depth, item, matrix
from mgdata.augment.view import AugmentedView, EpisodeTable, check_variants, landing, read_training
from mgdata.augment.write import materialize
from mgdata.episode.records import AUGMENTED_SCHEMA, provenance
from mgdata.zarr.augmented import AUG_COLUMNS, AUGMENTED_KIND, AugmentedShard, open_shard, shard_kind

__all__ = ["AUG_COLUMNS", "AUGMENTED_KIND", "AUGMENTED_SCHEMA", "DEGREES", "FLIP_VARIANTS", "VARIANTS",
           "AugmentedShard", "AugmentedView", "EpisodeTable", "augment", "augment_depth", "check_variants", "item",
           "landing", "materialize", "matrix", "open_shard", "overlay", "provenance", "read_training", "shard_kind",
           "variants_sheet"]
