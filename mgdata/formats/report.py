"""What checking one file found: the :class:`Report` every format's validator fills, and the checks
that every episode format shares (docs/DESIGN.md §4)."""

from __future__ import annotations

from dataclasses import dataclass, field

from mgdata.episode.records import Episode, index_of_angle

__all__ = ["MAX_LISTED", "Report", "check_angle", "count_episode", "listed"]

MAX_LISTED = 5


@dataclass
class Report:
    """What validate found in one file: ``bad`` rows, ``damaged`` data, ``notes`` (all three make it
    INVALID) and ``remarks`` that do not (an older shard without checksums)."""

    path: str
    kind: str = "?"
    unit: str = "episodes"
    episodes: int = 0
    positives: int = 0
    bad: list[str] = field(default_factory=list)
    damaged: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    remarks: list[str] = field(default_factory=list)
    fatal: str | None = None

    @property
    def ok(self) -> bool:
        return self.fatal is None and not self.bad and not self.damaged and not self.notes

    def line(self) -> str:
        if self.fatal:
            fatal = self.fatal.removeprefix(f"{self.path}: ")  # the line names the path once
            return f"INVALID {self.path}: {fatal}"
        head = f"{'ok' if self.ok else 'INVALID'} {self.path}: {self.kind}, {self.episodes} {self.unit} " \
               f"({self.positives} positive, {self.episodes - self.positives} negative)"
        extra = [*self.notes]
        if self.damaged:
            extra.append(f"damaged: {listed(self.damaged)}")
        if self.bad:
            extra.append(f"{len(self.bad)} bad rows: {listed(self.bad)}")
        extra += self.remarks
        return head + ("; " + "; ".join(extra) if extra else "")


def listed(items: list[str]) -> str:
    """The first :data:`MAX_LISTED` of ``items``, and how many there are in all."""
    return "; ".join(items[:MAX_LISTED]) + (f" … ({len(items)} in all)" if len(items) > MAX_LISTED else "")


def check_angle(report: Report, where: str, ep: Episode) -> None:
    """A bad row where the grasp's angle bin is not the bin of its angle."""
    g = ep.grasp
    if index_of_angle(g.angle) != g.angle_index:
        report.bad.append(f"{where}: grasp.angle_index {g.angle_index} is not the bin of grasp.angle {g.angle:.4f} "
                          f"(bin {index_of_angle(g.angle)})")


def count_episode(report: Report, episode_id, label: int, ids: set) -> None:
    """Count one episode and its label; a bad row where its id was seen before."""
    report.positives += label
    if episode_id in ids:
        report.bad.append(f"episode_id {episode_id} appears twice")
    ids.add(episode_id)
