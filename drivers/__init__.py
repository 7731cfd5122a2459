"""Links that move bytes (serial, any pyserial URL) and the typed CompassBoard driver.

Drivers never import mocks/ or bench/. ``open_board(port)`` is the one way in.
"""

from .board import BoardInfo, CompassBoard, FlippedReading, RawReading, open_board
from .clock import Clock, ManualClock, SystemClock
from .errors import (
                     BoardResetError,
                     CompassError,
                     CompassTimeoutError,
                     DeviceError,
                     LinkError,
                     NotFittedError,
                     PortNotFoundError,
                     PortSpecError,
                     ProtocolError,
                     StageFault,
)

__all__ = [
    "BoardInfo", "CompassBoard", "FlippedReading", "RawReading", "open_board",
    "Clock", "ManualClock", "SystemClock",
    "BoardResetError", "CompassError", "CompassTimeoutError", "DeviceError", "LinkError", "NotFittedError",
    "PortNotFoundError", "PortSpecError", "ProtocolError", "StageFault",
]
