"""The options of ``view`` and ``replay``, declared once (:func:`mgdata.options.option`): which
episodes to show and how many. Where the recording goes (``--save``, ``--connect``, ``--serve``,
``--frames``) stays a plain output argument, as every verb's outputs do, so a ``--config`` file
says what to show and the command line where."""

from __future__ import annotations

from dataclasses import dataclass

from mgdata.errors import DataError
from mgdata.options import check, option

from mgrobot.replay.select import LABELS, Selection, parse_ids

__all__ = ["ReplayOptions", "ViewOptions"]


def _episodes(what: str):
    return option(metavar="IDS", help=f"only the {what} with these episode ids (the id the viewer's summary shows), "
                                      "e.g. 0-9,15; an id several files share picks each")


def _label(what: str):
    return option(choices=sorted(LABELS), help=f"only the {what} whose grasp is a success or a failure")


def _objects(what: str):
    return option((), action="append", metavar="ID",
                  help=f"only the {what} grasping at object ID (a pile's mug#2 counts as mug; repeat the flag for "
                       "several)")


class _Picks:
    """What both verbs pick by: ``episodes``, ``label`` and ``object``, checked when made."""

    def __post_init__(self):
        check(self)
        self.selection()  # a bad --episodes is refused before any file is opened

    def selection(self) -> Selection:
        try:
            ranges = parse_ids(self.episodes) if self.episodes is not None else None
        except ValueError as e:
            raise DataError(f"--episodes: {e}") from None
        return Selection(ranges, LABELS.get(self.label), frozenset(self.object))


@dataclass(frozen=True)
class ViewOptions(_Picks):
    """Which episodes ``view`` shows."""

    episodes: str | None = _episodes("episodes")
    label: str | None = _label("episodes")
    object: tuple[str, ...] = _objects("episodes")
    limit: int | None = option(metavar="N", low=1, help="only the first N episodes (of the selection)")


@dataclass(frozen=True)
class ReplayOptions(_Picks):
    """Which trials ``replay`` plays back."""

    episodes: str | None = _episodes("trials")
    label: str | None = _label("trials")
    object: tuple[str, ...] = _objects("trials")
    trials: int = option(20, metavar="N", low=1, help="replay the first N trials (of the selection)")
