"""Links that move bytes (serial, any pyserial URL) and the typed CompassBoard driver.

Drivers never import mocks/ or bench/. ``open_board(port)`` is the one way in.
"""

from .board import DEFAULT_RESET_WAIT_S, BoardInfo, CompassBoard, FlippedReading, RawReading, open_board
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
from .transport import DEFAULT_TIMEOUT_S

__all__ = [
    "DEFAULT_RESET_WAIT_S", "DEFAULT_TIMEOUT_S", "BoardInfo", "CompassBoard", "FlippedReading", "RawReading",
    "open_board",
    "Clock", "ManualClock", "SystemClock",
    "BoardResetError", "CompassError", "CompassTimeoutError", "DeviceError", "ExitCode", "LinkError", "NotFittedError",
    "PortNotFoundError", "PortSpecError", "ProtocolError", "StageFault",
]
