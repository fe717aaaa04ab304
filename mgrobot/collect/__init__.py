"""Data collection: the corrective grasp strategy (or the random rule) in parallel workers."""
