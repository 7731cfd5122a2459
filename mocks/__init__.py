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

__all__ = ["Clock", "MockConfigError", "SimulatedBoard", "SystemClock", "register", "simulation_behind",
           "simulation_for_url"]


def register() -> None:
    """Let ``serial.serial_for_url`` open ``mock://`` port strings (idempotent)."""
    if "mocks" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("mocks")


def simulation_behind(endpoint: object) -> SimulatedBoard | None:
    """The in-process simulated board behind a link's endpoint (``CompassBoard.endpoint``), or None.

    The endpoint is the pyserial object of a ``mock://`` port or the fake bus of ``mock-i2c://``; for
    anything else (a real port, a pty to a simulator process) there is no simulation here.
    """
    from .i2c import FakeSMBus
    from .protocol_mock import Serial
    if isinstance(endpoint, Serial):
        return endpoint.simulation
    if isinstance(endpoint, FakeSMBus):
        return endpoint.target.board
    return None


def simulation_for_url(url: str, clock: Clock | None = None) -> SimulatedBoard:
    """The simulated board a ``mock://`` port string describes."""
    _, config = parse_mock_url(url)
    return SimulatedBoard(config, clock=clock)
