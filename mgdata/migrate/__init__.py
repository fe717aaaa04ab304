"""Schema migration: the registered hops (kept forever) and the rewriting of whole files."""

from mgdata.migrate.files import migrate_path, rewrite_mcap
from mgdata.migrate.hops import HOPS, chain, upgrade

__all__ = ["HOPS", "chain", "migrate_path", "rewrite_mcap", "upgrade"]
