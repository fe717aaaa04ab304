"""MCAP logs in the Foxglove schemas, one file per collector session (docs/DESIGN.md §4)."""

from mgdata.mcap.io import (EPISODE_TOPIC, IMAGE_TOPICS, McapReader, McapWriter, TruncatedMcapWarning, mcap_summary,
                            read_mcap)

__all__ = ["EPISODE_TOPIC", "IMAGE_TOPICS", "McapReader", "McapWriter", "TruncatedMcapWarning", "mcap_summary",
           "read_mcap"]
