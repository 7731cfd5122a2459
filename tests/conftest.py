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


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path) -> str:
    """A fresh, empty results database of each kind. PostgreSQL comes from $COMPASS_TEST_POSTGRES
    (.ci/run starts a server and sets it); under CI a missing server is a failure, not a skip."""
    import os
    import uuid
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'results.sqlite'}"
        return
    admin = os.environ.get("COMPASS_TEST_POSTGRES")
    if not admin:
        if os.environ.get("CI"):
            pytest.fail("CI needs a PostgreSQL server: .ci/run starts one and sets COMPASS_TEST_POSTGRES")
        pytest.skip("no PostgreSQL server: set COMPASS_TEST_POSTGRES=postgresql://user@host:port/db to test it")
    import psycopg
    name = f"compass_test_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    base, _, _ = admin.rpartition("/")
    yield f"{base}/{name}"
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
