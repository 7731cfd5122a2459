"""The board suite passes however the simulator was left (issue 30): after `heading --count 2`, a stream
host stopped by SIGINT or SIGKILL, and a station run; the simulator is a separate process on a pty."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections.abc import Iterator

import pytest

from drivers.board import open_board
from firmware_protocol import messages as m
from firmware_protocol.crc import crc16_ccitt_false
from firmware_protocol.messages import Polarity
from tests.suite_runner import ROOT, STATE_TESTS, assert_suite_passes, heading_run, station_calibrate, stream_stopped_by


@pytest.fixture(scope="module")
def simulator() -> Iterator[tuple[str, str]]:
    """(board pty, turntable pty) of `compass-bench mock --pty --grbl` with a fast table (720 deg/s, 7200 deg/s^2, as
    test_labgrid's: the station's turn and its eight verify moves take some 2 s, not the 15 s of --grbl-fast, and the
    continuous run still passes with the same fit; the state the station leaves the board in is under test, not its
    timing)."""
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "mock", "--pty", "--grbl", "--grbl-speed", "720",
                             "--grbl-accel", "7200", "mock://?profile=typical&seed=3"], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    lines = [proc.stdout.readline().strip() for _ in range(3)]
    ports = {line.split(":", 1)[0]: line.split(":", 1)[1].strip() for line in lines[1:]}
    try:
        yield lines[0], ports["grbl"]
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _state(port: str) -> tuple[Polarity, tuple[int, int, int], bool]:
    with open_board(port) as board:
        s = board.get_state()
        return s.polarity, s.dac_codes, s.streaming


def test_after_heading_the_whole_suite_passes(simulator) -> None:
    # PROTOCOL.md R9.2-starting-state
    port, _ = simulator
    heading_run(port)
    assert any(_state(port)[1]), "heading's feedback loop left no current: this test would prove nothing"
    assert_suite_passes(port)
    assert _state(port) == (Polarity.SET, (0, 0, 0), False)  # and the suite leaves the starting state behind


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["sigint", "sigkill"])
def test_after_a_stream_host_was_stopped_the_suite_passes(simulator, sig: signal.Signals) -> None:
    # PROTOCOL.md R9.2-starting-state R4.9-host-stops
    port, _ = simulator
    stream_stopped_by(port, sig)
    assert_suite_passes(port, "-k", STATE_TESTS)


def test_after_a_station_run_the_suite_passes(simulator, tmp_path) -> None:
    # PROTOCOL.md R9.2-starting-state
    port, grbl = simulator
    station_calibrate(port, grbl, tmp_path, steps=20)  # its results database in tmp_path, not the working folder
    assert_suite_passes(port, "-k", STATE_TESTS)


def test_after_a_half_written_calibration_the_destructive_suite_passes(simulator) -> None:
    """A host that died between CAL_WRITE_BEGIN and COMMIT leaves a write open; the destructive suite and checks
    still pass, and the record the board had is the one it has after them (R9.2-starting-state, R4.12-during-write)."""
    port, _ = simulator
    record = bytes(range(40))
    with open_board(port) as board:
        board.cal_write(record, 2)
        board.transport.request(m.CalWriteBegin(16, crc16_ccitt_false(bytes(16)), 2), idempotent=True, work_s=0.1)
        board.transport.request(m.CalWriteData(0, bytes(8)), idempotent=True, work_s=0.1)  # and then it died
    assert_suite_passes(port, "--compass-destructive", "-k", "calibration or conformance_destructive or reset")
    with open_board(port) as board:
        assert board.cal_read() == (2, record)
        board.cal_erase()
