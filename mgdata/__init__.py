"""MetaGrasp recording formats: schemas, episodes, MCAP logs, Zarr shards and the tools around them.

Imports neither torch nor sapien; the torch Dataset lives in :mod:`mgmodel.loader`.
"""

__version__ = "0.1.0"
