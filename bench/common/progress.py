"""Progress on long work: a bar on a terminal, plain lines otherwise (logs, CI).

Every call of a :class:`ProgressBar` is a *progress event*, numbered from 1 in a process. For
tests of interruption at any moment (the kill harness), two environment variables act on them:

- ``COMPASS_KILL_AT_EVENT=N`` sends this process a signal at its N-th event (SIGINT, as Ctrl-C;
  ``COMPASS_KILL_SIGNAL=TERM`` or ``KILL`` or any other name chooses another); ``=note:TEXT`` at the
  first event whose note is TEXT (a moment by name, such as the station's ``record``);
- ``COMPASS_PROGRESS_TRACE=1`` writes ``progress-event N: LABEL NOTE`` to stderr at each event, so a
  test can count a command's events and pick some at random.

``tests/killharness.py`` runs a command under both.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import TextIO

_events = 0
_events_lock = threading.Lock()


def progress_event(label: str = "", note: str = "") -> int:
    """Count one progress event; act on COMPASS_KILL_AT_EVENT / COMPASS_PROGRESS_TRACE. Returns its number."""
    global _events
    with _events_lock:
        _events += 1
        n = _events
    if os.environ.get("COMPASS_PROGRESS_TRACE"):
        sys.stderr.write(f"progress-event {n}: {label} {note}".rstrip() + "\n")
        sys.stderr.flush()
    at = os.environ.get("COMPASS_KILL_AT_EVENT")
    if at and ((at.strip().isdigit() and int(at) == n) or (at.startswith("note:") and note == at[5:])):
        name = os.environ.get("COMPASS_KILL_SIGNAL", "INT").upper().removeprefix("SIG")
        os.kill(os.getpid(), getattr(signal, f"SIG{name}"))
    return n


class ProgressBar:
    def __init__(self, label: str, stream: TextIO | None = None, width: int = 30, quiet: bool = False) -> None:
        self.label = label
        self.stream = stream or sys.stderr
        self.width = width
        self.quiet = quiet
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_tenth = -1
        self._last_note = ""

    def __call__(self, done: int, total: int, note: str = "") -> None:
        progress_event(self.label, note)
        self._last_note = ""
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
        if tenth == self._last_tenth and done < total:
            return
        self._last_tenth = tenth
        self.stream.write(f"{self.label}: {done}/{total} {note}\n")
        self.stream.flush()

    def note(self, text: str) -> None:
        """A stage of the work that has no count of its own (a fit, a record): said by name, with no "0/1"."""
        progress_event(self.label, text)
        if self.quiet or text == self._last_note:
            return
        self._last_note = text
        self._last_tenth = -1  # the next counted line shows, whatever its tenth
        if self.tty:
            self.stream.write(f"\r\x1b[K{self.label}: {text}")
        else:
            self.stream.write(f"{self.label}: {text}\n")
        self.stream.flush()
