"""Progress that reaches a log file: :class:`Ticker` says one plain line every ``every_s``
seconds (none for a phase shorter than that) with the work done, the rate and the time left.
Evaluation, the demo's held-out scoring, the online API and :mod:`dvlo4d.training.runtime_callbacks` use
it where no terminal shows a bar (:func:`is_terminal`)."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import TextIO


def clock_text(seconds: float) -> str:
    s = max(int(round(seconds)), 0)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def is_terminal(stream: TextIO | None = None) -> bool:
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class Ticker:
    """``done`` of ``total`` units of one phase, said every ``every_s`` seconds of ``clock``."""

    def __init__(
        self,
        what: str,
        total: int | None,
        unit: str = "pairs",
        every_s: float = 10.0,
        say: Callable[[str], None] = print,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.what, self.total, self.unit, self.every_s = what, total, unit, every_s
        self.say, self.clock = say, clock
        self.done = 0
        self.lines = 0
        self._start = self._last = clock()

    def line(self) -> str:
        elapsed = self.clock() - self._start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        if self.total:
            left = (self.total - self.done) / rate if rate > 0 else math.inf
            eta = f", ~{clock_text(left)} left" if math.isfinite(left) else ""
            return (
                f"{self.what}: {self.done}/{self.total} {self.unit} ({100 * self.done / self.total:.0f} %), "
                f"{rate:.2f} {self.unit}/s, {clock_text(elapsed)} elapsed{eta}"
            )
        return f"{self.what}: {self.done} {self.unit}, {rate:.2f} {self.unit}/s, {clock_text(elapsed)} elapsed"

    def update(self, n: int = 1) -> None:
        self.done += n
        now = self.clock()
        if now - self._last >= self.every_s:
            self._last = now
            self.lines += 1
            self.say(self.line())

    def finish(self) -> None:
        """A last line, only when the phase said something before (a long phase's end)."""
        if self.lines:
            self.say(self.line())
