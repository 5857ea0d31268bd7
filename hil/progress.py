"""A one-line progress bar on stderr, drawn only on a terminal and only once a run has lasted a second."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """Call with a fraction in [0, 1]; :meth:`close` ends the line if anything was drawn."""

    def __init__(self, label: str, stream: TextIO | None = None, delay: float = 1.0, width: int = 30) -> None:
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.delay = delay
        self.width = width
        self.start = time.monotonic()
        self.drawn = False
        self._last = -1

    def __call__(self, fraction: float) -> None:
        if not self.enabled or time.monotonic() - self.start < self.delay:
            return
        pct = int(100 * fraction)
        if pct == self._last:
            return
        self._last = pct
        filled = int(self.width * fraction)
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {pct:3d}%")
        self.stream.flush()
        self.drawn = True

    def close(self) -> None:
        """Finish the line."""
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()
            self.drawn = False
