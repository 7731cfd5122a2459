"""Links that move bytes (serial, any pyserial URL) and the typed CompassBoard driver.

Drivers never import mocks/ or bench/. ``open_board(port)`` is the one way in.

The names below load on first use (PEP 562), so that importing a light module of this package
(``drivers.errors``, ``drivers.timing``, ``drivers.clock``) does not load pyserial and the codec: the
command line's ``--help`` needs the error classes and the timing defaults, not a link (issue 28, start-up).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # what the names are, for the type checker; at run time they load on first use
    from .board import BoardInfo, CompassBoard, FlippedReading, RawReading, open_board
    from .clock import Clock, ManualClock, SystemClock
    from .errors import (
        BoardResetError,
        CompassError,
        CompassTimeoutError,
        DeviceError,
        ExitCode,
        LinkError,
        NotFittedError,
        PortNotFoundError,
        PortSpecError,
        ProtocolError,
        StageFault,
    )
    from .timing import DEFAULT_RESET_WAIT_S, DEFAULT_TIMEOUT_S

_MODULE_OF = {
    **dict.fromkeys(("BoardInfo", "CompassBoard", "FlippedReading", "RawReading", "open_board"), ".board"),
    **dict.fromkeys(("Clock", "ManualClock", "SystemClock"), ".clock"),
    **dict.fromkeys(("BoardResetError", "CompassError", "CompassTimeoutError", "DeviceError", "ExitCode", "LinkError",
                     "NotFittedError", "PortNotFoundError", "PortSpecError", "ProtocolError", "StageFault"), ".errors"),
    **dict.fromkeys(("DEFAULT_RESET_WAIT_S", "DEFAULT_TIMEOUT_S"), ".timing"),
}

__all__ = [
    "DEFAULT_RESET_WAIT_S", "DEFAULT_TIMEOUT_S", "BoardInfo", "CompassBoard", "FlippedReading", "RawReading",
    "open_board",
    "Clock", "ManualClock", "SystemClock",
    "BoardResetError", "CompassError", "CompassTimeoutError", "DeviceError", "ExitCode", "LinkError", "NotFittedError",
    "PortNotFoundError", "PortSpecError", "ProtocolError", "StageFault",
]


def __getattr__(name: str) -> object:
    """Load a public name's module on first use."""
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'drivers' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
