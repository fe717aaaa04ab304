"""MetaGrasp recording formats: schemas, episodes, MCAP logs, Zarr shards and the tools around them.

Imports neither torch nor sapien; the torch Dataset lives in :mod:`mgmodel.loader`. Where each
concern lives: docs/DESIGN.md §2.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
