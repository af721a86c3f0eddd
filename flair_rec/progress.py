"""Progress lines for long commands: one line on stderr at most every few seconds.

``flair-rec collect``, ``evaluate``, ``export``, ``catalog index`` (and ``train`` when its
stdout is not a terminal, where no progress bar can be drawn: CI logs, ``nohup``, pipes)
print lines such as::

    collect: 120/400 episodes (30%), 5.1 s, ETA 11.9 s

to stderr, so stdout stays the command's result. The interval is
``FLAIR_REC_PROGRESS_SECONDS`` (default 10; 0 prints every update); work that ends
before the first interval prints nothing, work that printed a line ends with a final one.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from flair_rec.utils import env_float

DEFAULT_INTERVAL_S = 10.0
INTERVAL_ENV = "FLAIR_REC_PROGRESS_SECONDS"


def progress_interval() -> float:
    """Seconds between progress lines (``FLAIR_REC_PROGRESS_SECONDS``, default 10)."""
    return max(0.0, env_float(INTERVAL_ENV, DEFAULT_INTERVAL_S))


class ProgressLines:
    """``update(done)`` prints ``label: done/total unit (pct), elapsed, ETA`` when the
    interval has passed; ``finish()`` prints the last line once."""

    def __init__(self, label: str, total: int | None = None, unit: str = "",
                 stream: TextIO | None = None, interval: float | None = None) -> None:
        self.label, self.total, self.unit = label, total, unit
        self.stream = stream
        self.interval = progress_interval() if interval is None else float(interval)
        self.start = self.last = time.monotonic()
        self.done = 0
        self.finished = False
        self.printed = False

    def _write(self, text: str) -> None:
        stream = self.stream if self.stream is not None else sys.stderr
        print(text, file=stream, flush=True)
        self.printed = True

    def line(self, extra: str = "") -> str:
        elapsed = time.monotonic() - self.start
        unit = f" {self.unit}" if self.unit else ""
        if self.total:
            share = self.done / self.total
            text = f"{self.label}: {self.done}/{self.total}{unit} ({100 * share:.0f}%), " \
                   f"{elapsed:.1f} s"
            if 0 < share < 1:
                text += f", ETA {elapsed * (1 - share) / share:.1f} s"
        else:
            text = f"{self.label}: {self.done}{unit}, {elapsed:.1f} s"
        return f"{text}{', ' + extra if extra else ''}"

    def update(self, done: int, extra: str = "") -> None:
        self.done = int(done)
        now = time.monotonic()
        if now - self.last >= self.interval:
            self.last = now
            self._write(self.line(extra))

    def stage(self, message: str) -> None:
        """A line for a step of work that has no count (export, index builds), when the
        interval has passed since the last line."""
        now = time.monotonic()
        if now - self.last >= self.interval:
            self.last = now
            self._write(f"{self.label}: {message} ({now - self.start:.1f} s)")

    def finish(self, extra: str = "") -> None:
        if not self.finished:
            self.finished = True
            if self.total:
                self.done = self.total
            if self.printed or self.interval == 0:
                self._write(self.line(extra))
