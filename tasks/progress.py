"""Progress of long stage work on stderr: one redrawn line on a terminal, plain lines otherwise.

A `\\r`-redrawn line is unreadable in a log file or CI output, so when the stream is not a
terminal every update is its own line (at most one per `min_interval_s`, the last always).
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """`Progress("extract", 96, unit="image").update(done)`; `close()` ends the line."""

    def __init__(
        self,
        label: str,
        total: int,
        unit: str = "item",
        stream: TextIO | None = None,
        min_interval_s: float = 1.0,
    ) -> None:
        self.label, self.total, self.unit = label, total, unit
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.min_interval_s = min_interval_s
        self._t0 = time.perf_counter()
        self._last = -float("inf")
        self._drawn = False

    def update(self, done: int, note: str = "") -> None:
        now = time.perf_counter()
        final = done >= self.total
        if not self.tty and not final and now - self._last < self.min_interval_s:
            return
        self._last = now
        rate = (now - self._t0) / max(done, 1)
        text = f"{self.label}: {self.unit} {done}/{self.total}  {rate:5.1f} s/{self.unit}"
        text += f"  {note}" if note else ""
        if self.tty:
            print(f"\r{text:<70}", end="", file=self.stream, flush=True)
            self._drawn = True
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self.tty and self._drawn:
            print(file=self.stream, flush=True)
        self._drawn = False


__all__ = ["Progress"]
