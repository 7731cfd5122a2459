"""Injectable time: every wait in drivers and the simulator goes through a Clock.

It lives below both drivers/ and mocks/ (siblings that never import each other) because both need it:
the host for its deadlines (PROTOCOL.md §6), the simulated board for its conversion and settle times.

Tests hand a ManualClock to both the driver and the simulated board, so simulated
conversion times, settle times and deadlines cost no real time.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """What every wait needs: the time now and a way to let time pass."""

    def monotonic(self) -> float:
        """Seconds on a clock that never goes back."""
    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` pass (nothing for zero or less)."""


class SystemClock:
    """Real time."""

    def monotonic(self) -> float:
        """time.monotonic()."""
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        """time.sleep(), for positive durations."""
        if seconds > 0:
            time.sleep(seconds)


class ManualClock:
    """Simulated time: ``sleep`` advances it at once."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start

    def monotonic(self) -> float:
        """The simulated time now."""
        return self.now

    def sleep(self, seconds: float) -> None:
        """Advance the simulated time at once."""
        if seconds > 0:
            self.now += seconds

    advance = sleep
