"""Shared fixtures: the simulated board opened through the real serial driver, on simulated time."""

from __future__ import annotations

import serial
import pytest

import mocks
from drivers import CompassBoard, ManualClock, open_board
from mocks.firmware import SimulatedBoard

mocks.register()


def open_sim(url: str = "mock://", clock: ManualClock | None = None, **kwargs) -> tuple[CompassBoard, SimulatedBoard]:
    """A CompassBoard on ``url`` through pyserial's mock:// handler, both on the same simulated clock."""
    clock = clock or ManualClock()
    port = serial.serial_for_url(url, clock=clock)
    board = open_board(url, clock=clock, serial_instance=port, **kwargs)
    return board, port.simulation


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()
