"""SIGTERM as Ctrl-C: a service manager's stop (or `kill PID`) ends the work the way an interrupt does, so every
context manager (the serial port's lock file, a board, a partial output) is left as after Ctrl-C, never
abandoned (issue 29)."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt inside the block (the main thread only; elsewhere signals are left alone)."""
    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt
    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
