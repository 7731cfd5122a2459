"""The ATmega328P board's parts at their pins (firmware_protocol/c/ports/atmega328p/README.md).

The image is the .hex a user flashes; it links no sensor model. kmz_simavr holds the firmware to the
ADS1220's, DAC8554's and flip driver's datasheets: a deliberately broken driver (built with EXTRA_CFLAGS)
is reported as a violation and makes the runner exit non-zero. Behind the parts the runner's C physics is
pinned to mocks/physics.py by vectors/physics.json, and a heading set through the runner's control
endpoint is read back within 0.2 deg after a calibration made on this very board.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from drivers.board import open_board
from drivers.errors import DeviceError
from firmware_protocol import messages as m
from tests.mcu_harness import PORTS, Simavr
from tools import gen_physics_vectors

PORT_DIR = PORTS / "atmega328p"


# the fixtures firmware (the build) and avr (its .hex under kmz_simavr) are conftest.py's


def test_the_image_links_no_sensor_model_and_the_hex_is_the_elf(firmware: Path) -> None:
    symbols = subprocess.run(["avr-nm", str(firmware / "kmz_atmega328p.elf")], check=True, capture_output=True,
                             text=True).stdout
    assert "sensor" not in symbols.lower() and "frontend_read_adc" in symbols
    # the .hex holds exactly the .elf's flash image (.text and .data), the bytes avrdude writes
    flash = bytearray()
    for line in (firmware / "kmz_atmega328p.hex").read_text().split():
        record = bytes.fromhex(line[1:])
        assert sum(record) & 0xFF == 0, line  # the record's checksum
        if record[3] == 0:  # a data record: length, address, type, data, checksum
            address, data = int.from_bytes(record[1:3], "big"), record[4:4 + record[0]]
            flash.extend(bytes(max(0, address - len(flash))))
            flash[address:address + len(data)] = data
    binary = firmware / "flash.bin"
    subprocess.run(["avr-objcopy", "-O", "binary", "-R", ".eeprom", str(firmware / "kmz_atmega328p.elf"),
                    str(binary)], check=True)
    assert bytes(flash) == binary.read_bytes()


def test_the_runner_physics_is_mocks_physics(firmware: Path) -> None:
    """vectors/physics.json is what mocks/physics.py gives, and the runner's C physics gives the same."""
    assert gen_physics_vectors.main(["--check"]) == 0, "run python -m tools.gen_physics_vectors"
    cases = json.loads(gen_physics_vectors.VECTORS.read_text())
    assert len(cases) >= 50
    lines = "\n".join(gen_physics_vectors.checker_line(c) for c in cases) + "\n"
    out = subprocess.run([str(firmware / "kmz_physics_check")], input=lines, capture_output=True, text=True,
                         check=True, timeout=30).stdout.splitlines()
    assert len(out) == len(cases)
    for case, line in zip(cases, out, strict=True):
        volts, code = line.split()
        assert float(volts) == pytest.approx(case["preamp_v"], abs=1e-9), case["name"]
        assert int(code) == case["adc_code"], case["name"]


def test_the_control_endpoint_sets_the_heading_and_tells_the_truth(avr: Simavr) -> None:
    assert avr.command("ping") == "ok pong"
    assert avr.command("set heading_deg 90") == "ok"
    assert avr.command("get heading_deg") == "ok 90"
    truth = json.loads(avr.command("truth").split(" ", 1)[1])
    described = json.loads(avr.command("describe").split(" ", 1)[1])
    # level at 90 deg: the earth's horizontal 48 cos 67 A/m points along -y, plus the board's hard iron
    horizontal = 48.0 * 0.3907311284892737
    assert truth["field_at_board_a_per_m"][1] == pytest.approx(-horizontal + described["hard_iron_a_per_m"][1])
    assert avr.command("set nonsense 1").startswith("error unknown key 'nonsense'")
    assert avr.command("set heading_deg north").startswith("error usage: set KEY VALUE")
    assert avr.command("set heading_deg 0") == "ok"


def test_the_dac_sets_the_coil_current(avr: Simavr) -> None:
    """SET_COMPENSATION reaches the coil through the DAC8554 and the driver: +/-10 mA over the codes."""
    from firmware_protocol.messages import Axis
    with open_board(avr.port) as board:
        try:
            for axis, ma in ((Axis.X, 2.5), (Axis.Y, -7.25)):
                board.set_compensation_ma(axis, ma)
                truth = json.loads(avr.command("truth").split(" ", 1)[1])
                assert truth["coil_current_ma"][int(axis)] == pytest.approx(ma, abs=10.0 / 32768)  # one code
        finally:
            board.set_compensation_ma(Axis.X, 0.0)
            board.set_compensation_ma(Axis.Y, 0.0)


def test_the_temperature_is_the_adcs_internal_sensor(avr: Simavr) -> None:
    """READ_TEMPERATURE reads the ADS1220's sensor: 0.03125 degC a code, converted at most every 100 ms."""
    with open_board(avr.port) as board:
        try:
            for set_c in (-12.3, 61.7):
                assert avr.command(f"set temperature_c {set_c}") == "ok"
                deadline = time.monotonic() + 5.0  # the firmware converts again 100 ms (its time) after the last
                while (reading := board.read_temperature_c()) != pytest.approx(set_c, abs=0.03125):
                    assert time.monotonic() < deadline, reading
                    time.sleep(0.05)
        finally:
            assert avr.command("set temperature_c 25") == "ok"


def test_an_adc_that_never_answers_gives_an_error_not_a_hang(avr: Simavr) -> None:
    with open_board(avr.port) as board:
        assert avr.command("fault adc silent") == "ok"
        try:
            with pytest.raises(DeviceError) as raised:
                board.read_raw(averaging=4)
        finally:
            assert avr.command("fault adc ok") == "ok"
        assert raised.value.code == m.ErrorCode.HARDWARE_FAULT
        board.read_raw(averaging=4)  # answered again once the part is back


def test_the_stream_at_its_advertised_minimum_period_drops_nothing(avr: Simavr, capsys) -> None:
    """`compass-bench stream --period-us 0` (flipped, two axes): the period PROTOCOL.md 4.9 builds from
    IDENTIFY's figures, and every sample of 5 s at it sent (benchmarks/stream_rate.py runs 20 s)."""
    from bench.cli import main
    with open_board(avr.port) as board:
        info = board.info
    capsys.readouterr()
    assert main(["--json", "stream", "--port", avr.port, "--period-us", "0", "--seconds", "5"]) == 0
    report = json.loads([line for line in capsys.readouterr().out.splitlines() if line.startswith("{")][-1])
    assert report["sample_period_us"] == 2 * (2 * info.conversion_time_us + info.flip_settle_us)
    assert report["samples_received"] == report["board_sent"] > 0  # what the board counted sent, all arrived
    assert report["board_dropped"] == 0 and report["samples_lost"] == 0, report


def test_a_stream_at_the_minimum_period_right_after_reset_reads_only_finished_conversions(firmware: Path) -> None:
    """RESET (the watchdog's reboot, as the conformance check's) and at once a flipped two-axis stream at period 0,
    from idle and from mid-stream: the runner's ADS1220 counts no violation, so no RDATA came before DRDY fell.
    A reset zeroes the MCU's PIND but not the part's DRDY pin; a runner that let PIND read low after it had the
    firmware read stale results."""
    machine = Simavr(firmware)
    samples = []
    try:
        with open_board(machine.port) as board:
            for streaming_at_reset in (False, True):  # idle, then mid-stream with a conversion in flight
                if streaming_at_reset:
                    board.start_stream(flip=True, period_us=0)
                    board.stream_frames(0.05)
                board.reset()
                board.start_stream(flip=True, period_us=0)
                samples.append(sum(f.sample_count for f in board.stream_frames(0.2)))
                board.stop_stream()
        violations = machine.report()["violations"]
    finally:
        status, err = machine.close()
    assert min(samples) > 0, samples
    assert violations == 0 and status == 0 and "violation" not in err, err


class ControlStage:
    """The runner's control endpoint as a turntable: move_to sets heading_deg."""

    supports_tilt = False

    def __init__(self, avr: Simavr) -> None:
        self.avr = avr

    def move_to(self, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> None:
        assert self.avr.command(f"set heading_deg {heading_deg!r}") == "ok"

    def close(self) -> None:
        pass


def test_heading_within_0_2_deg_at_eight_angles_after_calibration(avr: Simavr, tmp_path: Path, capsys) -> None:
    """A direct calibration on the AVR image (twelve headings through the control endpoint, the host's fit),
    then `heading --count 3` at eight angles set the same way: each within 0.2 deg of the angle set."""
    from bench.cli import main
    from bench.procedures.capture import capture_turntable
    with open_board(avr.port) as board:
        capture = capture_turntable(board, ControlStage(avr), range(0, 360, 30), averaging=16)
    capture.write_csv(tmp_path / "turn.csv")
    cal = tmp_path / "cal.json"
    assert main(["fit", str(tmp_path / "turn.csv"), "--out", str(cal)]) == 0
    assert main(["cal", "write", str(cal), "--port", avr.port]) == 0
    errors = []
    for angle in (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0):
        avr.command(f"set heading_deg {angle!r}")
        capsys.readouterr()
        assert main(["--json", "heading", "--port", avr.port, "--count", "3"]) == 0
        readings = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
        assert len(readings) == 3
        errors += [(r["heading_deg"] - angle + 180.0) % 360.0 - 180.0 for r in readings]
    with open_board(avr.port) as board:
        board.cal_erase()
    assert max(abs(e) for e in errors) < 0.2, errors


BROKEN = {
    "KMZ_BROKEN_SPI_MODE": "ADS1220: SPI mode 0",
    "KMZ_BROKEN_EARLY_READ": "ADS1220: RDATA before DRDY fell",
    "KMZ_BROKEN_FLIP_LONG": "flip driver: SET (PD6) pulse 20.",
}


@pytest.mark.parametrize("flag", sorted(BROKEN))
def test_a_broken_driver_is_reported_by_the_runner(flag: str, firmware: Path, tmp_path: Path) -> None:
    """The same firmware with one driver broken: the runner names the violation and exits 3."""
    # the tested build with only the drivers' object rebuilt under the flag (the runner and the rest as they are)
    broken = tmp_path / "build"
    shutil.copytree(firmware, broken, symlinks=True)
    for stale in ("frontend.o", "kmz_atmega328p.elf", "kmz_atmega328p.hex"):
        (broken / stale).unlink()
    subprocess.run(["make", "-s", "-C", str(PORT_DIR), f"BUILD={broken}", f"EXTRA_CFLAGS=-D{flag}"], check=True,
                   capture_output=True, text=True)
    assert (broken / "kmz_atmega328p.hex").read_bytes() != (firmware / "kmz_atmega328p.hex").read_bytes()
    machine = Simavr(broken)
    try:
        with open_board(machine.port) as board:
            try:
                board.read_flipped(averaging=2)
            except DeviceError:
                pass  # a broken SPI mode garbles the ADC's answers: the board may say so
        violations = machine.report()["violations"]
    finally:
        status, err = machine.close()
    assert violations > 0
    assert status == 3, err
    assert f"kmz_simavr: violation: {BROKEN[flag]}" in err, err
