"""Interoperability: the C board firmware on a pty, driven by this host tool unchanged.

Uses .ci/run's build (COMPASS_C_BUILD), or builds firmware_protocol/c/build itself when cmake and a
C compiler are installed.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from bench.cli import main
from tests.suite_runner import (
    STATE_TESTS,
    assert_suite_passes,
    heading_run,
    station_run,
    stream_stopped_by,
    turned_by,
)

ROOT = Path(__file__).resolve().parents[3]


def _program(name: str = "kmz_sim_board") -> Path:
    """A C host build (the pty firmware, or the I2C-over-TCP one): .ci/run's build, or one made here."""
    prebuilt = os.environ.get("COMPASS_C_BUILD")  # .ci/run's fresh build of this tree
    build = Path(prebuilt) if prebuilt else ROOT / "firmware_protocol" / "c" / "build"
    program = build / name
    if prebuilt and program.exists():
        return program
    if shutil.which("cmake") and (shutil.which("cc") or shutil.which("gcc")):
        # built again every run (cmake rebuilds what changed): a build left from older sources would be tested instead
        subprocess.run(["cmake", "-S", str(ROOT / "firmware_protocol" / "c"), "-B", str(build)], check=True,
                       capture_output=True)
        subprocess.run(["cmake", "--build", str(build), "--target", name], check=True, capture_output=True)
        return program
    if os.environ.get("CI"):
        pytest.fail(f"the C firmware was not built: {program} (.ci/run builds it)")
    missing = [tool for tool, found in (("cmake", shutil.which("cmake")), ("a C compiler (cc or gcc)", shutil.which(
        "cc") or shutil.which("gcc"))) if not found]
    pytest.skip(f"the C firmware needs cmake and a C compiler to build; {' and '.join(missing)} is not on this "
                "machine's PATH (apt-get install cmake gcc)")


@contextmanager
def c_board(*args: str, program: str = "kmz_sim_board") -> Iterator[str]:
    """The C firmware's host build running; yields the port string it prints (a pty, or i2c-tcp://)."""
    with c_board_process(*args, program=program) as (port, _):
        yield port


@contextmanager
def c_board_process(*args: str, program: str = "kmz_sim_board") -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """:func:`c_board` and the process (its stdin a pipe: ``--stdin`` reads heading lines from it)."""
    proc = subprocess.Popen([str(_program(program)), *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    port = proc.stdout.readline().strip()
    try:
        yield port, proc
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_info_read_and_heading_against_the_c_firmware(capsys) -> None:
    with c_board("30") as port:
        assert main(["info", "--port", port, "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["serial_number"] == "C-SIM-0001" and info["protocol_version"] in (1, 2)
        assert main(["read", "--port", port, "--json"]) == 0
        read = json.loads(capsys.readouterr().out)
        assert read["axes"]["x"]["offset_mv_per_v"] == pytest.approx(0.4, abs=1e-3)
        assert main(["heading", "--port", port, "--count", "2", "--json"]) == 0
        for line in capsys.readouterr().out.splitlines():
            assert json.loads(line)["heading_deg"] == pytest.approx(30.0, abs=0.05)


def test_board_level_suite_against_the_c_firmware() -> None:
    """After `heading --count 2` (its loop's currents left set) and after a stream host killed mid-stream (the
    board left streaming), the suite passes: it starts from PROTOCOL.md 9.2's state without a RESET (issue 30)."""
    with c_board() as port:
        heading_run(port)
        out = assert_suite_passes(port)
        stream_stopped_by(port, signal.SIGKILL)
        assert_suite_passes(port, "-k", STATE_TESTS)
    assert "needs the simulator's truth" in out  # the tests that need the Python simulator skip


def _stdin_heading(proc: subprocess.Popen[str]) -> Callable[[float], None]:
    """Turn the host build started with --stdin: one "heading DEG" line, answered "ok" within 5 s."""
    assert proc.stdin is not None and proc.stdout is not None
    stdin, stdout = proc.stdin, proc.stdout

    def turn(heading_deg: float) -> None:
        stdin.write(f"heading {heading_deg!r}\n")
        stdin.flush()
        ready, _, _ = select.select([stdout], [], [], 5.0)
        answer = stdout.readline().strip() if ready else ""
        assert answer == "ok", f"kmz_sim_board --stdin answered {answer!r} to a heading line, expected ok (a build " \
                               f"older than --stdin? rebuild it: {_program()})"
    return turn


@pytest.mark.slow  # a whole station run in real time (~16 s); the AVR image's station run and suite stay in the default
def test_board_level_suite_after_a_station_run_on_the_c_firmware(tmp_path: Path) -> None:
    """Issue 30: a station run (calibrate to PASS at 20 steps, the host build turned by `mock --grbl-for` through
    its --stdin heading lines) leaves the board as a station does, its calibration written; the suite's tests
    that read levels pass after it (PROTOCOL.md R9.2-starting-state)."""
    from drivers.board import open_board

    with c_board_process("--stdin") as (port, proc):
        turn = _stdin_heading(proc)
        turn(0.0)  # a build older than --stdin fails here, naming itself
        with turned_by(turn) as control:
            station_run(port, control, tmp_path, steps=20)
        with open_board(port) as board:
            assert board.cal_info().valid  # the station wrote its calibration: the board is as a station leaves it
        assert_suite_passes(port, "-k", STATE_TESTS)


def test_calibration_written_by_the_host_is_read_by_the_firmware(tmp_path, capsys) -> None:
    csv_path = tmp_path / "c.csv"
    import math
    rows = ["x,y,heading_deg"] + [f"{18.75 * math.cos(math.radians(p)) + 1.0},{-18.75 * math.sin(math.radians(p))},{p}"
                                  for p in range(0, 360, 10)]
    csv_path.write_text("\n".join(rows) + "\n")
    cal = tmp_path / "cal.json"
    assert main(["fit", str(csv_path), "--out", str(cal), "--json"]) == 0
    capsys.readouterr()
    with c_board() as port:
        assert main(["cal", "write", str(cal), "--port", port]) == 0
        capsys.readouterr()
        assert main(["cal", "show", "--port", port, "--json"]) == 0
        shown = json.loads(capsys.readouterr().out)
        assert shown["model"] == "REFERENCE_ANGLE" and shown["storage"]["generation"] == 1
        # the CSV carries no coil currents: an open-loop record, used by an open-loop heading only
        assert main(["heading", "--port", port, "--count", "1", "--json", "--open-loop"]) == 0
        reading = json.loads(capsys.readouterr().out)
        assert reading["calibration"] == "board"


def test_conformance_transcripts_pass_on_the_c_firmware_over_serial() -> None:
    from bench.cli import open_port
    from bench.integrations.conformance import run_conformance
    with c_board() as port:
        board = open_port(port)
        with board:
            results = run_conformance(board, destructive=True, sensor_model=True)  # the host HAL is §9.3's model
    failed = [r for r in results if r.result == "FAIL"]
    assert not failed, failed
    assert sum(r.result == "PASS" for r in results) >= 25
    assert {r.check: r.result for r in results}["sensor_model_conventions"] == "PASS"


@pytest.mark.parametrize("through", [(), ("--twi",)], ids=["register_file", "avr_twi_driver"])
def test_conformance_command_passes_on_the_c_register_file_over_i2c_tcp(capsys, through: tuple[str, ...]) -> None:
    """The user's path: run the C firmware's I2C host build, point `compass-bench conformance` at the port it prints.

    With --twi every transfer goes byte by byte through the ATmega328P's TWI target driver and a register-level
    model of the part's TWI (issue 33, item 8: Debian's simavr 1.6 cannot play an outside master faithfully)."""
    with c_board(*through, program="kmz_i2c_bridge") as port:
        assert port.startswith("i2c-tcp://127.0.0.1:")
        assert main(["conformance", "--port", port, "--destructive", "--sensor-model", "--json"]) == 0
        rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert not [r for r in rows if r["result"] == "FAIL"], rows
    passed = {r["check"] for r in rows if r["result"] == "PASS"}
    assert len(passed) >= 15
    # the I2C-only register checks and the destructive storage and reset checks ran, not skipped
    assert {"i2c_registers", "calibration_storage", "reset", "stream_runs_and_stops",
            "sensor_model_conventions"} <= passed  # reading values checked: the host HAL is §9.3's model


def test_info_read_heading_and_stream_over_i2c_tcp_against_the_c_firmware(capsys) -> None:
    with c_board("30", program="kmz_i2c_bridge") as port:
        assert main(["info", "--port", port, "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["serial_number"] == "C-SIM-0001" and info["port"] == port
        assert main(["read", "--port", port, "--json"]) == 0
        read = json.loads(capsys.readouterr().out)
        # the C host HAL's bridge offsets (0.4 and -0.6 mV/V), recovered by flipping over I2C
        assert read["axes"]["x"]["offset_mv_per_v"] == pytest.approx(0.4, abs=1e-3)
        assert read["axes"]["y"]["offset_mv_per_v"] == pytest.approx(-0.6, abs=1e-3)
        assert main(["heading", "--port", port, "--count", "2", "--json"]) == 0
        for line in capsys.readouterr().out.splitlines():
            assert json.loads(line)["heading_deg"] == pytest.approx(30.0, abs=0.05)
        # a stream slow enough for a line-per-transfer link, then the next command finds the board idle
        assert main(["stream", "--port", port, "--seconds", "0.3", "--period-us", "20000", "--json"]) == 0
        summary = json.loads(capsys.readouterr().out.splitlines()[-1])
        assert summary["samples_received"] > 0 and summary["samples_lost"] == 0
        assert main(["info", "--port", port]) == 0


def test_samples_a_stalled_board_skipped_are_counted_dropped_over_i2c() -> None:
    """PROTOCOL.md R7.5-fifo and R4.9-frames: FIFO_STATUS's dropped since start counts every sample whose counter
    went by unsent. The bridge is stopped (SIGSTOP) for 0.4 s mid-stream at a 10 ms period: the board, further
    behind than it catches up on (100 ms), skips about 30 periods, as a loaded host makes it do; over I2C those
    were not counted (FIFO_STATUS counted FIFO overflows only), so conformance saw gaps with 0 dropped."""
    import time

    from drivers.board import open_board
    with c_board_process(program="kmz_i2c_bridge") as (port, proc), open_board(port) as board:
        board.start_stream(flip=False, period_us=10_000)
        frames = board.stream_frames(0.2)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(0.4)
        proc.send_signal(signal.SIGCONT)
        deadline = time.monotonic() + 0.3
        while time.monotonic() < deadline:
            frames += board.stream_frames(0.05)
        sent, dropped = board.stop_stream()
        frames += board.stream_frames(0.1)
    counters = [f.first_counter + k for f in frames for k in range(f.sample_count)]
    missing = counters[-1] + 1 - len(counters)
    assert len(counters) == sent and counters == sorted(set(counters))
    assert missing >= 20  # the stop skipped periods: this test would prove nothing otherwise
    assert dropped == missing  # every one counted


def test_a_second_host_on_the_i2c_tcp_bridge_is_told_the_board_is_in_use(capsys) -> None:
    from drivers import open_board
    with c_board(program="kmz_i2c_bridge") as port:
        with open_board(port):
            assert main(["info", "--port", port]) == 3
    err = capsys.readouterr().err
    assert "in use by another host" in err and err.count("\n") == 1


@pytest.mark.parametrize("program", ["kmz_sim_board", "kmz_i2c_bridge"])
def test_a_format_3_record_is_stored_and_read_back_by_the_c_firmware(tmp_path, capsys, program: str) -> None:
    """PROTOCOL.md 5.1's largest record (388 bytes, the coils' tempcos at 364..387) through the C storage, over
    serial and over I2C: the storage keeps it opaque, the host reads the tempcos back from the slot."""
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"model": "ELLIPSE", "dims": 2, "offset": [1.0, 0.0], "matrix": [[1, 0], [0, 1]],
                               "field_strength": 18.75, "board_serial": "C-SIM-0001", "measurement_mode": "feedback",
                               "calibration_temperature_c": 25.0, "coil_tempco_x_pct_per_k": 0.0104,
                               "coil_tempco_y_pct_per_k": 0.0096}))
    with c_board(program=program) as port:
        assert main(["cal", "write", str(cal), "--port", port]) == 0
        capsys.readouterr()
        assert main(["cal", "show", "--port", port, "--json"]) == 0
        shown = json.loads(capsys.readouterr().out)
    assert shown["format"] == 3 and shown["storage"]["length"] == 388
    assert (shown["coil_tempco_x_pct_per_k"], shown["coil_tempco_y_pct_per_k"]) == (0.0104, 0.0096)
