"""Power switches: the simulated board's supply switched in-process and through a simulator process's control
endpoint; a hung or unpowered board comes back only through a power cycle, with its NVM and a new boot count."""

from __future__ import annotations

import pytest

from bench.station.power import (
    ControlPowerSwitch,
    PowerError,
    PowerSpecError,
    PowerSwitch,
    SimulationPowerSwitch,
    open_power_switch,
)
from drivers import CompassError, CompassTimeoutError, ManualClock, open_board
from firmware_protocol.calibration import RECORD_FORMAT, CalibrationRecord
from mocks.control import execute
from tests.bench.cli.test_cli import mock_process
from tests.conftest import open_sim

RECORD = CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, 2.0), matrix=((1.0, 0.0), (0.0, 1.0)),
                           field_strength=18.0, board_serial="PWR")


def test_a_hung_board_answers_again_only_after_a_power_cycle_with_its_boot_counter_up(link) -> None:
    board, sim = open_sim("mock://?profile=ideal&hang_after=5", link=link, timeout_s=0.05, retries=1)
    switch = open_power_switch("mock", board)
    assert isinstance(switch, PowerSwitch) and switch.name == "mock"
    boots = board.info.boot_counter
    with pytest.raises(CompassError):  # serial: no reply in time; I2C: the target NACKs
        for _ in range(10):
            board.read_raw()
    assert sim.commands == 5  # the fifth command: never answered
    assert sim.hung and sim.powered  # powered and silent: switching on again does nothing
    switch.on()
    with pytest.raises(CompassError):
        board.read_raw()
    t0 = board.clock.monotonic()
    switch.cycle(off_s=2.0)
    assert board.clock.monotonic() - t0 == pytest.approx(2.0)  # the off time is the injected clock's
    assert board.identify().boot_counter == boots + 1
    for _ in range(10):
        board.read_raw()  # a hang happens once: the cycled board works


def test_an_unpowered_board_is_silent_and_boots_with_its_calibration_on() -> None:
    board, sim = open_sim("mock://?profile=ideal", timeout_s=0.05, retries=1)
    board.cal_write(RECORD.pack(), RECORD_FORMAT)
    switch = SimulationPowerSwitch(sim)
    switch.off()
    assert not sim.powered
    with pytest.raises(CompassTimeoutError):
        board.ping()
    switch.on()
    assert sim.powered
    assert board.identify().boot_counter == 2
    assert board.cal_read() == (RECORD_FORMAT, RECORD.pack())


def test_control_command_power_states() -> None:
    _, sim = open_sim("mock://?profile=ideal")
    assert execute(sim, "power state") == 'ok {"powered":true,"hung":false,"boot_counter":1}'
    assert execute(sim, "power off") == 'ok {"powered":false,"hung":false,"boot_counter":1}'
    assert execute(sim, "power on") == 'ok {"powered":true,"hung":false,"boot_counter":2}'
    assert execute(sim, "power cycle") == 'ok {"powered":true,"hung":false,"boot_counter":3}'
    assert execute(sim, "power").startswith("error usage: power off|on|cycle|state")
    assert execute(sim, "power sideways").startswith("error usage")


def test_control_endpoint_switch_cycles_a_simulator_process() -> None:
    with mock_process("--pty", "mock://?profile=ideal&hang_after=4") as (port, control):
        host, _, number = control.split(" ", 1)[1].rpartition(":")
        clock = ManualClock()
        switch = open_power_switch(f"mock-control:{host}:{number}", clock=clock)
        assert isinstance(switch, ControlPowerSwitch)
        board = open_board(port, timeout_s=0.3, retries=1)
        try:
            assert board.info.boot_counter == 1
            with pytest.raises(CompassTimeoutError):
                for _ in range(10):
                    board.ping()
            assert switch.request("power state") == {"powered": True, "hung": True, "boot_counter": 1}
            switch.cycle(off_s=30.0)  # thirty seconds off on the injected clock, none of them real
            assert clock.monotonic() == pytest.approx(1030.0)
            assert board.identify().boot_counter == 2
            board.ping()
        finally:
            board.close()


def test_a_switch_that_does_not_answer_is_an_error_not_a_hang() -> None:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    switch = open_power_switch(f"mock-control:127.0.0.1:{free}")
    with pytest.raises(PowerError, match="power switch 127.0.0.1:"):
        switch.cycle(off_s=0.0)


@pytest.mark.parametrize(("spec", "says"), [
    ("plug:3", "unknown power switch; expected one of labgrid:..., mock, mock-control:..."),
    ("mock-control:nohost", "expected mock-control:HOST:PORT"),
    ("mock-control:127.0.0.1:99999", "expected mock-control:HOST:PORT"),
    ("mock:x", "takes nothing after it"),
    ("mock", "use it with --port mock://"),
])
def test_bad_power_specs_are_named(spec: str, says: str) -> None:
    with pytest.raises(PowerSpecError, match=None) as info:
        open_power_switch(spec)
    assert says in str(info.value)
