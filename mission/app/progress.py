"""The status line `formation` keeps on stderr while a flight or a sweep runs."""
from __future__ import annotations

import sys
import time


class Progress:
    """One self-overwriting status line on stderr (a plain line per update when not a terminal)."""

    def __init__(self, total_s: float, label: str):
        self.total_s, self.label = total_s, label
        self.tty = sys.stderr.isatty()
        self.wall0 = time.monotonic()

    def __call__(self, t: float, status: str = "") -> None:
        frac = min(1.0, t / self.total_s) if self.total_s > 0 else 1.0
        bar = "#" * int(20 * frac)
        line = f"{self.label} [{bar:<20}] {status} ({time.monotonic() - self.wall0:.1f}s wall)"
        if self.tty:
            sys.stderr.write("\r" + line[:150].ljust(150))
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    def done(self) -> None:
        if self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()
