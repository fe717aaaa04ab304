"""``metagrasp validate``: read every episode of a file and say, in one line, whether all is valid."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

from mgdata.errors import DataError
from mgdata.formats import kind

__all__ = ["MAX_LISTED", "Report", "validate_path"]

MAX_LISTED = 5


@dataclass
class Report:
    path: str
    kind: str = "?"
    episodes: int = 0
    positives: int = 0
    bad: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    fatal: str | None = None

    @property
    def ok(self) -> bool:
        return self.fatal is None and not self.bad and not self.notes

    def line(self) -> str:
        if self.fatal:
            return f"INVALID {self.path}: {self.fatal}"
        head = f"{'ok' if self.ok else 'INVALID'} {self.path}: {self.kind}, {self.episodes} episodes " \
               f"({self.positives} positive, {self.episodes - self.positives} negative)"
        extra = [*self.notes]
        if self.bad:
            shown = "; ".join(self.bad[:MAX_LISTED])
            extra.append(f"{len(self.bad)} bad rows: {shown}{' …' if len(self.bad) > MAX_LISTED else ''}")
        return head + ("; " + "; ".join(extra) if extra else "")


def validate_path(path: str) -> Report:
    """Check one MCAP file or Zarr shard; never raises for bad data, the report says it."""
    report = Report(path)
    try:
        report.kind = kind(path)
        (_validate_mcap if report.kind == "mcap" else _validate_zarr)(path, report)
    except DataError as e:
        report.fatal = str(e)
    return report


def _validate_mcap(path: str, report: Report) -> None:
    from mgdata.mcap import McapReader, TruncatedMcapWarning

    reader = McapReader(path)
    ids = set()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TruncatedMcapWarning)
        for ep in reader.episodes():
            _count(report, ep, ids)
    for w in caught:
        if issubclass(w.category, TruncatedMcapWarning):
            report.notes.append(str(w.message))


def _validate_zarr(path: str, report: Report) -> None:
    from mgdata.zarr import ZarrShard

    shard = ZarrShard(path)
    ids = set()
    for i in range(len(shard)):
        try:
            ep = shard.episode(i)
        except DataError as e:
            report.bad.append(f"#{i}: {e}")
            continue
        _count(report, ep, ids)


def _count(report: Report, ep, ids: set) -> None:
    report.episodes += 1
    report.positives += ep.label
    if ep.episode_id in ids:
        report.bad.append(f"episode_id {ep.episode_id} appears twice")
    ids.add(ep.episode_id)
