"""One exception tree for everything that can go wrong between host and board.

Every message names the port and, where there is one, the command, so a single line
tells the user what failed and where.
"""

from __future__ import annotations

import enum


class ExitCode(enum.IntEnum):
    """Every exit code the command line ends with (README, "Exit codes"), the one place they are numbered.

    Here, beside the exception tree, because each error class carries the code it ends a command
    with; bench (the CLI, the station, the output rules) takes them from here.
    """

    OK = 0  # done; a station command: every board PASS or MARGINAL
    FAIL = 1  # a board FAILed its limits (a conformance run: the board does not conform)
    USAGE = 2  # bad input: arguments, port string, profile, file, an output path that cannot be a file
    LINK = 3  # the port cannot be opened or failed; an output file that cannot be written
    TIMEOUT = 4  # nothing answered within the deadline
    PROTOCOL = 5  # something answered, but not the protocol
    DEVICE = 6  # the board answered with an error reply
    ERROR = 7  # once a station run has started, the station, the stage or the link failed
    BAD_CALIBRATION = 8  # the board's stored calibration cannot be used
    INTERNAL = 70  # a bug in this tool
    ABORTED = 130  # stopped with Ctrl-C (128 + SIGINT)


class CompassError(Exception):
    """Root of the driver's errors.

    Each class carries the exit code the command line ends with (README, "Exit codes"), so the CLI
    needs no isinstance ladder and a new error class states its own code where it is defined.
    """

    exit_code: int = ExitCode.DEVICE

    def __init__(self, message: str, *, port: str = "", command: str = "") -> None:
        self.port = port
        self.command = command
        where = ": ".join(part for part in (port, command) if part)
        super().__init__(f"{where}: {message}" if where else message)


class PortSpecError(CompassError):
    """The port string is not one this tool can open (unknown scheme, malformed, bad parameter)."""

    exit_code = ExitCode.USAGE


class LinkError(CompassError):
    """The link itself failed: cannot open, I/O error, device gone."""

    exit_code = ExitCode.LINK


class PortNotFoundError(LinkError):
    """No device at that path."""


class CompassTimeoutError(CompassError, TimeoutError):
    """No valid reply within the command's deadline (after any retries)."""

    exit_code = ExitCode.TIMEOUT


class ProtocolError(CompassError):
    """Bytes arrived that are not a valid answer: garbage, a wrong type, a bad payload."""

    exit_code = ExitCode.PROTOCOL


class DeviceError(CompassError):
    """The board answered with an ERROR reply."""

    exit_code = ExitCode.DEVICE

    def __init__(self, message: str, *, code: int, detail: int = 0, port: str = "", command: str = "") -> None:
        self.code = code
        self.detail = detail
        super().__init__(message, port=port, command=command)


class NotFittedError(CompassError):
    """The board says (IDENTIFY's feature bits) it lacks the part a command needs; nothing was sent."""

    exit_code = ExitCode.DEVICE


class BoardResetError(CompassError):
    """The board reset during a command that cannot be safely repeated."""


class StageFault(CompassError):
    """The turntable (stage) failed, not the board: a station records it as ERROR, never as a board FAIL."""

    exit_code = ExitCode.ERROR
