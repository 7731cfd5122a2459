"""Shared fixtures: the simulated board opened through the real serial driver, on simulated time."""

from __future__ import annotations

import serial
import pytest

import mocks
from drivers import CompassBoard, ManualClock, open_board
from mocks.firmware import SimulatedBoard

mocks.register()


LINKS = ("serial", "i2c")


def open_sim(url: str = "mock://", clock: ManualClock | None = None, link: str = "serial",
             **kwargs) -> tuple[CompassBoard, SimulatedBoard]:
    """A CompassBoard on the simulated board ``url`` describes, driver and board on one simulated clock.

    ``link="serial"``: through pyserial's mock:// handler; ``link="i2c"``: the same board as an
    I2C target on the fake smbus2 bus (``mock-i2c://``), through the real I2C driver.
    """
    clock = clock or ManualClock()
    if link == "i2c":
        from mocks.i2c import bus_for_url
        i2c_url = "mock-i2c://" + url.split("://", 1)[1]
        bus, _ = bus_for_url(i2c_url, clock=clock)
        board = open_board(i2c_url, clock=clock, i2c_bus=bus, **kwargs)
        return board, bus.target.board
    port = serial.serial_for_url(url, clock=clock)
    board = open_board(url, clock=clock, serial_instance=port, **kwargs)
    return board, port.simulation


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture(params=LINKS)
def link(request) -> str:
    """Board-level tests take this to run over both links."""
    return request.param
