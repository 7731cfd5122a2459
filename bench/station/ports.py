"""Opening a board by its port string: every scheme the tool accepts (bench.station.registry, docs/plugins.md).

``open_port`` is the one opener for the command line, the web station, the OpenHTF plug and the pytest
plugin: a serial port or any pyserial URL, ``i2c:``/``i2c-tcp:``, the simulator's ``mock://`` and
``mock-i2c://``, ``labgrid:FILE`` and plugins' schemes.
"""

from __future__ import annotations

from typing import Any

from bench.station import registry
from bench.station.registry import Kind
from drivers import CompassBoard, PortSpecError, open_board


def open_port(port: str, **kwargs: Any) -> CompassBoard:
    """The board on ``port`` (kwargs go to drivers.open_board: timeout_s, reset_wait_s, clock, ...).

    Raises:
        PortSpecError: a malformed port string, or a scheme whose optional package is not installed.
        CompassError: the board could not be opened or identified.
    """
    name = port.split(":", 1)[0].lower() if ":" in port else ""
    found = registry.find(Kind.PORT, name) if name else None
    if found is None or name == "serial":
        found = registry.find(Kind.PORT, "serial")
    assert found is not None  # a built-in
    try:
        opener = registry.load(found)
    except registry.MissingExtra as exc:
        raise PortSpecError(str(exc), port=port) from None
    board: CompassBoard = opener(port, **kwargs)
    return board


def simulator_urls() -> None:
    """Register the simulator's mock:// URL handler with pyserial (the simulator itself loads only when opened)."""
    import mocks  # the mock:// URL handler; the simulator itself loads only when such a port is opened
    mocks.register()


def open_serial(port: str, **kwargs: Any) -> CompassBoard:
    """A serial port, any pyserial URL, ``i2c:BUS[:ADDR]`` or ``i2c-tcp:HOST:PORT``: drivers.open_board."""
    simulator_urls()
    return _refused_as_spec(port, lambda: open_board(port, **kwargs))


def _simulated_clock(port: str, scheme: str, kwargs: dict[str, Any]) -> Any:
    """The clock host and simulated board share: the caller's, or a ManualClock for ``simulated_time=true``
    (mocks/config.py), or None (real time). A malformed port string is left to the simulator to refuse."""
    if kwargs.get("clock") is not None:
        return kwargs["clock"]
    from mocks.config import MockConfigError, parse_mock_url
    try:
        simulated = parse_mock_url(port, scheme=scheme, allow_netloc=scheme == "mock-i2c")[1]["simulated_time"]
    except MockConfigError:
        return None
    if not simulated:
        return None
    from drivers import ManualClock
    return ManualClock()


def open_mock(port: str, **kwargs: Any) -> CompassBoard:
    """``mock://[?OPTIONS]``: the in-process simulated board, through pyserial's URL handler.

    The board runs on the driver's clock (``clock``, or simulated time with the key ``simulated_time=true``), as
    ``mock-i2c://``'s does: a ManualClock makes its waits (boot, conversions, reply timeouts) cost no real time,
    and host and board never disagree on the time.
    """
    clock = _simulated_clock(port, "mock", kwargs)
    if clock is None or kwargs.get("serial_instance") is not None:
        return open_serial(port, **kwargs)
    simulator_urls()
    import serial
    kwargs["clock"] = clock
    return _refused_as_spec(port, lambda: open_board(port, serial_instance=serial.serial_for_url(port, clock=clock),
                                                      **kwargs))


def open_mock_i2c(port: str, **kwargs: Any) -> CompassBoard:
    """``mock-i2c://[?OPTIONS]``: the in-process simulated board on its simulated I2C bus (on the driver's clock,
    or simulated time with ``simulated_time=true``, as ``mock://``)."""
    simulator_urls()
    kwargs["clock"] = _simulated_clock(port, "mock-i2c", kwargs)

    def opened() -> CompassBoard:
        from mocks.i2c import bus_for_url
        bus, address = bus_for_url(port, clock=kwargs.get("clock"))
        return open_board(port, i2c_bus=bus, i2c_address=address, **kwargs)

    return _refused_as_spec(port, opened)


def _refused_as_spec(port: str, opened: Any) -> CompassBoard:
    try:
        board: CompassBoard = opened()
    except ValueError as exc:  # a mock:// string the simulator refused
        raise PortSpecError(str(exc), port=port) from None
    return board
