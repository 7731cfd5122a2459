"""Progress on long work: a bar on a terminal, plain lines otherwise (logs, CI)."""

from __future__ import annotations

import sys
from typing import TextIO


class ProgressBar:
    def __init__(self, label: str, stream: TextIO | None = None, width: int = 30, quiet: bool = False) -> None:
        self.label = label
        self.stream = stream or sys.stderr
        self.width = width
        self.quiet = quiet
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_tenth = -1

    def __call__(self, done: int, total: int, note: str = "") -> None:
        if self.quiet or total <= 0:
            return
        if self.tty:
            filled = int(self.width * done / total)
            bar = "#" * filled + "-" * (self.width - filled)
            self.stream.write(f"\r\x1b[K{self.label} [{bar}] {done}/{total} {note}")
            if done >= total:
                self.stream.write("\n")
            self.stream.flush()
            return
        tenth = int(10 * done / total)
        if tenth != self._last_tenth or done >= total:
            self._last_tenth = tenth
            self.stream.write(f"{self.label}: {done}/{total} {note}\n")
            self.stream.flush()
