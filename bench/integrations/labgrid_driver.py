"""labgrid: a compass board as a labgrid environment or place describes it (docs/integrations.md, "labgrid").

This module imports labgrid (the optional extra ``labgrid``); nothing else in the tool does, so the tool runs
without it. A labgrid environment file names it under ``imports:`` and then describes a board:

- ``CompassBoardDriver`` binds the board's serial port: a local ``RawSerialPort``/``USBSerialPort`` or a
  ``NetworkSerialPort`` (a port exported by a labgrid-exporter through ser2net, reached with ``RemotePlace``),
  and optionally a power driver (any labgrid ``PowerProtocol`` driver: ``ExternalPowerDriver``,
  ``NetworkPowerDriver``, ...); it opens the board as a :class:`drivers.CompassBoard`.
- ``CompassTurntableDriver`` binds the GRBL turntable's serial port, local or exported, for the station's
  ``--stage labgrid``.

compass-bench opens the target ``main`` of such a file with ``--lg-env FILE`` (or ``--port labgrid:FILE``);
the board suite with labgrid's own pytest plugin: ``pytest -p labgrid --lg-env FILE tests/board``. A place
acquired by someone else is refused by labgrid's coordinator with its own words, in one line.
"""

from __future__ import annotations

import os
from typing import Any

import attr
from labgrid.driver.common import Driver
from labgrid.factory import target_factory
from labgrid.protocol import PowerProtocol
from labgrid.resource.base import SerialPort
from labgrid.util.proxy import proxymanager

from bench.station.power import DriverPowerSwitch, PowerSpecError, PowerSwitch
from bench.station.stages import open_stage
from drivers import (
    DEFAULT_RESET_WAIT_S,
    DEFAULT_TIMEOUT_S,
    Clock,
    CompassBoard,
    LinkError,
    PortSpecError,
    SystemClock,
    open_board,
)
from drivers.stage import Stage

TARGET = "main"  # the target labgrid's pytest plugin calls `target`, and labgrid-client's default role
_drivers: dict[str, CompassBoardDriver] = {}  # by the board's port string: to find its target again


def serial_url(resource: Any) -> tuple[str, int]:
    """The pyserial port string and baud rate of a labgrid serial resource, local or exported.

    An exported port is served by ser2net: RFC 2217 by default (``?ign_set_control``: ser2net on a tty
    does not answer SET_CONTROL, as labgrid's own SerialDriver knows), raw TCP with ``protocol: raw``.
    """
    if isinstance(resource, SerialPort):
        if not resource.port:
            raise PortSpecError(f"labgrid resource {resource.name or type(resource).__name__} has no port (is the "
                                f"device plugged in?)", port=str(resource))
        return str(resource.port), int(resource.speed)
    host, port = proxymanager.get_host_and_port(resource)
    if resource.protocol == "rfc2217":
        return f"rfc2217://{host}:{port}?ign_set_control", int(resource.speed)
    if resource.protocol == "raw":
        return f"socket://{host}:{port}", int(resource.speed)
    raise PortSpecError(f"labgrid NetworkSerialPort protocol {resource.protocol!r}: expected rfc2217 or raw",
                        port=f"{host}:{port}")


@target_factory.reg_driver
@attr.s(eq=False)
class CompassBoardDriver(Driver):
    """A KMZ52 compass board on a serial port, local or exported; optionally behind a power switch.

    Args (environment file):
        timeout (float): the reply deadline per command in seconds (compass-bench's --timeout, and its default)
        reset_wait (float): how long a booting board may stay silent (--reset-wait, and its default)
    """

    bindings = {"port": {"SerialPort", "NetworkSerialPort"}, "power": {"PowerProtocol", None}}

    timeout = attr.ib(default=DEFAULT_TIMEOUT_S, converter=float)
    reset_wait = attr.ib(default=DEFAULT_RESET_WAIT_S, converter=float)

    @property
    def url(self) -> str:
        """The pyserial port string of the bound port (a device path, or rfc2217:// or socket:// of ser2net)."""
        return serial_url(self.port)[0]

    @Driver.check_active
    def open_board(self, **kwargs: Any) -> CompassBoard:
        """The board, opened and identified; the caller closes it. ``kwargs`` go to drivers.open_board."""
        url, baudrate = serial_url(self.port)
        kwargs.setdefault("timeout_s", self.timeout)
        kwargs.setdefault("reset_wait_s", self.reset_wait)
        board = open_board(url, baudrate=baudrate, **kwargs)
        _drivers[board.port] = self
        return board

    @Driver.check_active
    def power_cycle(self) -> None:
        """Cycle the board's power through the bound labgrid power driver.

        Raises:
            LinkError: the target describes no power switch for this board.
        """
        if self.power is None:
            raise LinkError("the labgrid target has no power driver for this board (bind a PowerProtocol driver, "
                            "e.g. ExternalPowerDriver)", port=self.url)
        self.power.cycle()


@target_factory.reg_driver
@attr.s(eq=False)
class CompassTurntableDriver(Driver):
    """The GRBL turntable that turns a compass board, on a serial port, local or exported."""

    bindings = {"port": {"SerialPort", "NetworkSerialPort"}}

    @property
    def stage_spec(self) -> str:
        """The station's --stage for this turntable: grbl:PORT."""
        return "grbl:" + serial_url(self.port)[0]


# --- compass-bench's side: one environment per file and process, opened once -------------------------------

_environments: dict[str, Any] = {}


def _labgrid_errors() -> tuple[type[BaseException], ...]:
    from labgrid.binding import BindingError
    from labgrid.exceptions import InvalidConfigError, NoConfigFoundError, NoSupplierFoundError
    from labgrid.remote.client import Error as ClientError
    return (BindingError, InvalidConfigError, NoConfigFoundError, NoSupplierFoundError, ClientError,
            ConnectionError)


def labgrid_target(env_file: str) -> Any:
    """The target ``main`` of the environment ``env_file`` (a RemotePlace in it is looked up and checked).

    Raises:
        PortSpecError: the file is missing, not an environment, or has no target main.
        LinkError: labgrid refused: the coordinator is unreachable, the place is not acquired or is locked by
            someone else, a resource is missing.
    """
    from labgrid import Environment
    path = os.path.abspath(env_file)
    port = f"labgrid:{env_file}"
    if not os.path.isfile(path):
        raise PortSpecError(f"no such labgrid environment file {env_file!r}", port=port)
    try:
        env = _environments.get(path)
        if env is None:
            env = _environments[path] = Environment(config_file=path)
        target = env.get_target(TARGET)
    except (PortSpecError, LinkError):
        raise
    except _labgrid_errors() as exc:
        raise LinkError(f"labgrid: {_one_line(exc)}", port=port) from None
    except Exception as exc:  # a YAML or attribute mistake in the file: labgrid raises what its parser raises
        raise PortSpecError(f"not a usable labgrid environment: {type(exc).__name__}: {_one_line(exc)}",
                            port=port) from None
    if target is None:
        raise PortSpecError(f"the labgrid environment has no target {TARGET!r}", port=port)
    return target


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(getattr(exc, "msg", None) or exc).split())  # labgrid's attrs exceptions: in .msg
    return text.removeprefix("Error: ") or type(exc).__name__


def _driver(target: Any, cls: type[Driver], port: str) -> Any:
    try:
        return target.get_driver(cls)
    except _labgrid_errors() as exc:
        raise LinkError(f"labgrid: {_one_line(exc)}", port=port) from None


def open_labgrid_board(env_file: str, **kwargs: Any) -> CompassBoard:
    """The board the environment's target ``main`` describes with a CompassBoardDriver, opened and identified."""
    port = f"labgrid:{env_file}"
    driver = _driver(labgrid_target(env_file), CompassBoardDriver, port)
    return driver.open_board(**kwargs)


def board_driver(board: CompassBoard) -> CompassBoardDriver | None:
    """The CompassBoardDriver a board was opened through, or None (not opened through labgrid)."""
    return _drivers.get(board.port)


def turntable_stage(board: CompassBoard) -> str:
    """The --stage spec of the turntable in the target the board was opened through (``--stage labgrid``).

    Raises:
        PortSpecError: the board was not opened through labgrid, or its target has no CompassTurntableDriver.
    """
    driver = board_driver(board)
    if driver is None:
        raise PortSpecError("--stage labgrid: the board was not opened through labgrid (use --lg-env FILE)",
                            port=board.port)
    try:
        turntable = driver.target.get_driver(CompassTurntableDriver)
    except _labgrid_errors() as exc:
        raise PortSpecError(f"--stage labgrid: the labgrid target has no usable turntable: {_one_line(exc)}",
                            port=board.port) from None
    return str(turntable.stage_spec)


# --- power: a board's labgrid power driver, for bench.station.power's 'labgrid' switch (--power labgrid[:FILE]) -------

def power_driver(rest: str, board: CompassBoard | None) -> tuple[Any, str]:
    """The labgrid power driver (any ``PowerProtocol``) and its name in messages, for ``--power labgrid[:FILE]``.

    ``labgrid``: the one bound to the CompassBoardDriver the board was opened through; ``labgrid:FILE``: the
    power driver of FILE's target main, for a board on a port of its own.

    Raises:
        PortSpecError: no such labgrid target, board driver or power driver.
        LinkError: labgrid refused (the coordinator, a place not acquired by you).
    """
    if rest:
        return _driver(labgrid_target(rest), PowerProtocol, f"labgrid:{rest}"), f"labgrid:{rest}"
    driver = board_driver(board) if board is not None else None
    if driver is None:
        raise PortSpecError("--power labgrid switches the board opened through labgrid (--lg-env FILE); for a board "
                            "on a port of its own use --power labgrid:FILE")
    if driver.power is None:
        raise PortSpecError("--power labgrid: the labgrid target binds no power driver to its CompassBoardDriver "
                            "(add one, e.g. ExternalPowerDriver, to the environment file, before it)")
    return driver.power, f"labgrid:{type(driver.power).__name__}"


def open_labgrid_switch(rest: str, board: CompassBoard | None, clock: Clock | None) -> PowerSwitch:
    """``--power labgrid[:FILE]`` (bench.station.registry): the labgrid power driver, on the station's clock."""
    try:
        driver, name = power_driver(rest, board)
    except PortSpecError as exc:
        raise PowerSpecError(f"--power labgrid:{rest}: {exc}" if rest else str(exc)) from None
    return DriverPowerSwitch(driver, clock or (board.clock if board is not None else SystemClock()), name)


def open_labgrid_port(port: str, **kwargs: Any) -> CompassBoard:
    """``--port labgrid:FILE`` (bench.station.registry): the board of FILE's target main."""
    return open_labgrid_board(port[len("labgrid:"):], **kwargs)


def open_labgrid_stage(rest: str, board: CompassBoard, **options: Any) -> Stage:
    """``--stage labgrid`` (bench.station.registry): the turntable of the target the board was opened through."""
    return open_stage(turntable_stage(board), board, **options)
