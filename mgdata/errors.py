"""One exception type for every bad input, so the CLI can print one line and exit non-zero."""

__all__ = ["DataError", "VersionError"]


class DataError(ValueError):
    """Bad or unreadable data; the message is one line that says what and, where known, the fix."""


class VersionError(DataError):
    """A record or file carries a schema version this code cannot read as is."""
