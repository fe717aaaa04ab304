"""Progress of long work for people: a tqdm bar on a terminal, a plain line now and then elsewhere.

A piped or logged run (``metagrasp collect ... > run.log 2>&1``, a batch job) gets no bar (tqdm
writes carriage returns that a log file keeps as one endless line, and with ``disable=None`` it
writes nothing at all), so it would stay silent for minutes. :class:`Progress` prints ``DESC:
UNIT N/TOTAL (P %), POSTFIX, elapsed, eta`` lines instead, every ``every`` items and at least
every ``every_s`` seconds (default ``$METAGRASP_PROGRESS_SECONDS``, else 30), and one at the end
of finished work that printed any (short work stays silent: its result line says it all).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TextIO

__all__ = ["Progress", "clock", "every_seconds", "track"]


def every_seconds() -> float:
    """The longest silence of a logged run: ``$METAGRASP_PROGRESS_SECONDS``, else 30 s."""
    try:
        return max(0.0, float(os.environ.get("METAGRASP_PROGRESS_SECONDS", "30")))
    except ValueError:
        return 30.0


def clock(seconds: float) -> str:
    """``1h02m03s``, ``2m03s`` or ``3s``."""
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s" if m else f"{s}s"


class Progress:
    """``update(n, postfix)`` as work is done; ``close()`` at the end. ``enabled`` False shows nothing.

    ``every``: items between two lines (None: no count rule); ``every_s``: the longest silence in
    seconds (None: no time rule; negative: :func:`every_seconds`). Both apply only where the
    stream is not a terminal.
    """

    def __init__(self, total: int | None, desc: str, unit: str, initial: int = 0, enabled: bool = True,
                 every: int | None = None, every_s: float | None = -1.0, stream: TextIO | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self.total, self.n, self.first, self.desc, self.unit = total, initial, initial, desc, unit
        self.every, self.enabled = every, enabled
        self.every_s = every_seconds() if every_s is not None and every_s < 0 else every_s
        self.start = self.last_line = time.perf_counter()
        self.postfix = ""
        self.printed = initial
        self.lines = 0
        self.bar = None
        if enabled and _isatty(self.stream):
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True, file=self.stream,
                            smoothing=0.05)

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        self.n += n
        if postfix is not None:
            self.postfix = postfix
        if self.bar is not None:
            self.bar.update(n)
            if postfix is not None:
                self.bar.set_postfix_str(postfix, refresh=False)
        elif self.enabled and self._due():
            self.line()

    def _due(self) -> bool:
        if self.every is not None and self.n // self.every != self.printed // self.every:
            return True
        return self.every_s is not None and time.perf_counter() - self.last_line >= self.every_s

    def line(self) -> None:
        """Print the current state as one line (a no-op on a terminal, where the bar shows it)."""
        if self.bar is not None or not self.enabled:
            return
        now = time.perf_counter()
        elapsed, done = now - self.start, self.n - self.first
        head = f"{self.unit} {self.n}" + (f"/{self.total} ({100 * self.n / self.total:.0f} %)" if self.total else "")
        parts = [head] + ([self.postfix] if self.postfix else []) + [f"{clock(elapsed)} elapsed"]
        if self.total and done > 0 and self.n < self.total:
            parts.append(f"eta {clock(elapsed / done * (self.total - self.n))}")
        print(f"{self.desc}: " + ", ".join(parts), file=self.stream, flush=True)
        self.printed, self.last_line = self.n, now
        self.lines += 1

    def close(self, finished: bool = True) -> None:
        """End the bar; finished work that printed lines gets its last one (failed work ends on its error
        alone, short work on its result)."""
        if self.bar is not None:
            self.bar.close()
        elif self.enabled and finished and self.lines and self.n != self.printed:
            self.line()
        self.enabled = False


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def track(items: Iterable, desc: str, unit: str, total: int | None = None, enabled: bool = True,
          every_s: float | None = -1.0) -> Iterator:
    """``items`` one by one with a :class:`Progress` (the ``tqdm(iterable)`` of this module)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)
    bar = Progress(total, desc, unit, enabled=enabled, every_s=every_s)
    try:
        for item in items:
            yield item
            bar.update(1)
        bar.close()
    finally:
        bar.close(finished=False)
