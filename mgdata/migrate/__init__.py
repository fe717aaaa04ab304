"""Schema migration (docs/DESIGN.md §4): the registered hops, kept forever, and the rewriting of whole files."""

from mgdata.migrate.files import mcap_is_cut, mcap_version, migrate_path, rewrite_mcap
from mgdata.migrate.hops import HOPS, Hop, chain, upgrade

__all__ = ["HOPS", "Hop", "chain", "mcap_is_cut", "mcap_version", "migrate_path", "rewrite_mcap", "upgrade"]
