"""``metagrasp validate``: check everything a reader of a file uses, and say in one line whether all is valid.

Each format checks its own files (:attr:`mgdata.formats.Format.validate`: what a Zarr shard or an
MCAP log is checked for is said in :mod:`mgdata.formats.zarr_shards` and
:mod:`mgdata.formats.mcap_log`); a format without a validator is checked by reading every episode.
validate never raises: whatever the bytes, the report is one line.
"""

from __future__ import annotations

from mgdata.errors import DataError
from mgdata.formats import Format, format_of
from mgdata.formats.report import MAX_LISTED, Report, check_angle, count_episode
from mgdata.zarr.store import error_line

__all__ = ["MAX_LISTED", "Report", "validate_path"]


def validate_path(path: str) -> Report:
    """Check one file or store of any registered format; never raises, the report says it."""
    report = Report(path)
    try:
        fmt = format_of(path)
        report.kind = fmt.name
        (fmt.validate or _read_all(fmt))(path, report)
    except DataError as e:
        report.fatal = str(e)
    except Exception as e:  # a library's error on bytes it cannot parse is a finding too, never a traceback
        report.fatal = f"cannot be read ({type(e).__name__}: {error_line(e)})"
    return report


def _read_all(fmt: Format):
    """A validator for a format that has none: every episode must read, with unique ids and angle bins."""
    def check(path: str, report: Report) -> None:
        if fmt.read is None:
            raise DataError(f"{path}: {fmt.name} files cannot be checked (no reader)")
        ids: set[int] = set()
        for n, ep in enumerate(fmt.read(path)):
            report.episodes += 1
            count_episode(report, ep.episode_id, ep.label, ids)
            check_angle(report, f"#{n}", ep)
    return check
