"""The simulated compass board, reachable through the same links as a real one.

- ``mock://?key=value&...``: in-process, through pyserial's URL handlers (call
  :func:`register` once, as the CLI and the test plugin do);
- ``compass-bench mock --pty`` / ``--tcp``: a separate process (mocks.server).

Forward physics only; this package never imports bench/.
"""

from __future__ import annotations

import serial

from .config import MockConfigError, parse_mock_url
from .firmware import Clock, SimulatedBoard, SystemClock

__all__ = ["MockConfigError", "SimulatedBoard", "register", "simulation_for_url", "Clock", "SystemClock"]


def register() -> None:
    """Let ``serial.serial_for_url`` open ``mock://`` port strings (idempotent)."""
    if "mocks" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("mocks")


def simulation_for_url(url: str, clock: Clock | None = None) -> SimulatedBoard:
    """The simulated board a ``mock://`` port string describes."""
    _, config = parse_mock_url(url)
    return SimulatedBoard(config, clock=clock)
