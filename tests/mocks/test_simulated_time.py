"""``simulated_time=true``: a mock:// or mock-i2c:// port opened in process puts host and board on one simulated
clock. Waits cost no real time, but they still happen: a boot longer than the host's reset wait still fails."""

from __future__ import annotations

import json

import pytest

from bench.cli import main
from bench.station.ports import open_port
from bench.station.stages import simulation_behind
from drivers import CompassError, ManualClock


@pytest.mark.parametrize("scheme", ["mock", "mock-i2c"])
def test_host_and_board_share_one_simulated_clock(scheme: str) -> None:
    board = open_port(f"{scheme}://?profile=typical&seed=2&boot_ms=1500&simulated_time=true")
    try:
        sim = simulation_behind(board)
        assert isinstance(board.clock, ManualClock) and sim is not None and sim.clock is board.clock
        start = board.clock.monotonic()
        board.clock.sleep(7.0)
        assert sim.clock.monotonic() == start + 7.0  # the board sees the time the host let pass
    finally:
        board.close()


@pytest.mark.parametrize("scheme", ["mock", "mock-i2c"])
def test_without_the_key_the_board_keeps_real_time(scheme: str) -> None:
    board = open_port(f"{scheme}://?profile=typical&seed=2")
    try:
        assert not isinstance(board.clock, ManualClock)
        assert not isinstance(simulation_behind(board).clock, ManualClock)
    finally:
        board.close()


def test_a_boot_longer_than_the_reset_wait_still_fails_on_simulated_time() -> None:
    """The 1.5 s boot is waited out (simulated); one of 4 s is beyond the 3 s the host waits, as in real time."""
    with open_port("mock://?boot_ms=1500&simulated_time=true") as board:
        assert board.info.serial_number
    with pytest.raises(CompassError):
        open_port("mock://?boot_ms=4000&simulated_time=true", reset_wait_s=3.0)


def test_two_simulated_seconds_of_stream_hold_two_seconds_of_samples(capsys) -> None:
    code = main(["stream", "--port", "mock://?profile=typical&seed=2&simulated_time=true", "--seconds", "2",
                 "--period-us", "8000", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    report = json.loads(out)
    # a sample each 8 ms for 2 s: 250 samples (the host stops within a poll of the end), none lost
    assert report["samples_lost"] == 0 and report["samples_received"] == report["board_sent"]
    assert 250 <= report["samples_received"] <= 265, report


def test_a_simulator_process_refuses_simulated_time(capsys) -> None:
    code = main(["mock", "--pty", "mock://?simulated_time=true"])
    _, err = capsys.readouterr()
    assert code == 2 and "real time" in err and "simulated_time" in err and len(err.strip().splitlines()) == 1
