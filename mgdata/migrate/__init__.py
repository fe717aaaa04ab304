"""Schema migration (docs/DESIGN.md §4): the registered hops, kept forever, and the rewriting of whole files.

How each format's files are rewritten lives with the format (:mod:`mgdata.formats`); the MCAP
rewriting is re-exported here for the tools that copy a log through a transform.
"""

from mgdata.formats.mcap_log import mcap_is_cut, mcap_version, rewrite_mcap
from mgdata.migrate.files import migrate_path
from mgdata.migrate.hops import HOPS, Hop, chain, upgrade

__all__ = ["HOPS", "Hop", "chain", "mcap_is_cut", "mcap_version", "migrate_path", "rewrite_mcap", "upgrade"]
