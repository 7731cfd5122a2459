"""One exception tree for everything that can go wrong between host and board.

Every message names the port and, where there is one, the command, so a single line
tells the user what failed and where.
"""

from __future__ import annotations


class CompassError(Exception):
    """Root of the driver's errors.

    Each class carries the exit code the command line ends with (README, "Exit codes"), so the CLI
    needs no isinstance ladder and a new error class states its own code where it is defined.
    """

    exit_code = 6

    def __init__(self, message: str, *, port: str = "", command: str = "") -> None:
        self.port = port
        self.command = command
        where = ": ".join(part for part in (port, command) if part)
        super().__init__(f"{where}: {message}" if where else message)


class PortSpecError(CompassError):
    """The port string is not one this tool can open (unknown scheme, malformed, bad parameter)."""

    exit_code = 2


class LinkError(CompassError):
    """The link itself failed: cannot open, I/O error, device gone."""

    exit_code = 3


class PortNotFoundError(LinkError):
    """No device at that path."""


class CompassTimeoutError(CompassError, TimeoutError):
    """No valid reply within the command's deadline (after any retries)."""

    exit_code = 4


class ProtocolError(CompassError):
    """Bytes arrived that are not a valid answer: garbage, a wrong type, a bad payload."""

    exit_code = 5


class DeviceError(CompassError):
    """The board answered with an ERROR reply."""

    exit_code = 6

    def __init__(self, message: str, *, code: int, detail: int = 0, port: str = "", command: str = "") -> None:
        self.code = code
        self.detail = detail
        super().__init__(message, port=port, command=command)


class NotFittedError(CompassError):
    """The board says (IDENTIFY's feature bits) it lacks the part a command needs; nothing was sent."""

    exit_code = 6


class BoardResetError(CompassError):
    """The board reset during a command that cannot be safely repeated."""


class StageFault(CompassError):
    """The turntable (stage) failed, not the board: a station records it as ERROR, never as a board FAIL."""

    exit_code = 7
