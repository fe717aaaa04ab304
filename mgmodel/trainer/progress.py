"""Training progress for people: a tqdm bar on a terminal, a plain line every N steps elsewhere.

A piped or logged run (``metagrasp train ... > train.log 2>&1``, a batch job) gets no bar (tqdm
writes carriage returns that a log file keeps as one endless line), so it would stay silent for
minutes; :class:`StepProgress` prints ``train <arch>: step S/T (P %), loss L, R samples/s, elapsed,
eta`` lines instead, every ``every`` steps and at the end.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["DEFAULT_EVERY", "StepProgress"]

DEFAULT_EVERY = 50  # steps between two lines when the output is not a terminal


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s" if m else f"{s}s"


class StepProgress:
    """``update(loss, rate)`` once per step; ``close()`` at the end. ``enabled`` False shows nothing."""

    def __init__(self, total: int | None, initial: int, desc: str, enabled: bool = True,
                 every: int = DEFAULT_EVERY, stream: TextIO | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self.total, self.step, self.desc, self.every = total, initial, desc, max(1, every)
        self.enabled = enabled
        self.start, self.first = time.perf_counter(), initial
        self.loss: float | None = None
        self.rate: float | None = None
        self.printed = initial
        self.bar = None
        if enabled and _isatty(self.stream):
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit="step", dynamic_ncols=True, file=self.stream)

    def update(self, loss: float, rate: float, epoch: int) -> None:
        self.step += 1
        self.loss, self.rate = loss, rate
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{loss:.4f}", epoch=epoch, refresh=False)
        elif self.enabled and self.step % self.every == 0:
            self._line()

    def _line(self) -> None:
        elapsed = time.perf_counter() - self.start
        done = self.step - self.first
        parts = [f"step {self.step}"]
        if self.total:
            parts[0] += f"/{self.total} ({100 * self.step / self.total:.0f} %)"
        if self.loss is not None:
            parts.append(f"loss {self.loss:.4f}")
        if self.rate is not None:
            parts.append(f"{self.rate:.1f} samples/s")
        parts.append(f"{_clock(elapsed)} elapsed")
        if self.total and done > 0 and self.step < self.total:
            parts.append(f"eta {_clock(elapsed / done * (self.total - self.step))}")
        print(f"{self.desc}: " + ", ".join(parts), file=self.stream, flush=True)
        self.printed = self.step

    def close(self, finished: bool = True) -> None:
        """End the bar; a finished run's last step gets its line (a failed one ends on its error alone)."""
        if self.bar is not None:
            self.bar.close()
        elif self.enabled and finished and self.step != self.printed:
            self._line()
        self.enabled = False


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
