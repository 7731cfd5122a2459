"""The driver's clock: the neutral one from firmware_protocol.clock, re-exported for the driver API."""

from firmware_protocol.clock import Clock, ManualClock, SystemClock

__all__ = ["Clock", "ManualClock", "SystemClock"]
