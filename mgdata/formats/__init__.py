"""Recording formats as plug-ins: which format a path holds, and reading or writing episodes whatever it is.

The built-in formats (Zarr shards, MCAP logs) register themselves on import, Zarr first. Another
module adds one with :func:`register_format`; an installed package whose metadata declares an entry
point in the group ``metagrasp.formats`` is imported here, so its format registers for every verb
(docs/extending.md).
"""

from importlib.metadata import entry_points

from mgdata.formats.readwrite import Merge, iter_episodes, write_episodes
from mgdata.formats.registry import (DEFAULT_OUTPUT, Format, Migration, WriteOptions, format_of, formats, get_format,
                                     kind, output_format, register_format)
from mgdata.formats.report import Report
from mgdata.formats.zarr_shards import ZARR_SHARDS
from mgdata.formats.mcap_log import MCAP_LOG, MCAP_MAGIC

__all__ = ["DEFAULT_OUTPUT", "ENTRY_POINTS", "Format", "MCAP_LOG", "MCAP_MAGIC", "Merge", "Migration", "Report",
           "WriteOptions", "ZARR_SHARDS", "format_of", "formats", "get_format", "iter_episodes", "kind",
           "output_format", "register_format", "write_episodes"]

#: The entry-point group an installed package names its format module in.
ENTRY_POINTS = "metagrasp.formats"

for _plugin in entry_points(group=ENTRY_POINTS):
    _plugin.load()
