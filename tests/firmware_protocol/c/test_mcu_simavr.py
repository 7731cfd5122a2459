"""The C firmware on an 8-bit ATmega328P (2 KiB SRAM, 1 KiB EEPROM) under simavr, driven by the unchanged host.

The part runs in step with the wall clock (kmz_simavr), so its UART's bit times and the EEPROM's
3.4 ms a byte are real: calibration writes answer BUSY while the memory works (PROTOCOL.md §6), and
the host resends. max_payload is 140 (a version-2 board, §2.4), so two calibration slots of 16 + 464
bytes, the boot counter log and the settings byte fit the 1 KiB EEPROM.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.board import open_board
from tests.mcu_harness import (
    EMULATOR_SUITE_TIMING,
    EMULATOR_TIMING,
    ROOT,
    Simavr,
    largest_stack_frames,
    memory_bounds,
    object_frames,
    over_bounds,
    sizes,
    symbol_sizes,
)
from tests.suite_runner import STATE_TESTS, assert_suite_passes, heading_run, stream_stopped_by

PORTABLE_OBJECTS = ("crc.o", "cobs.o", "frame.o", "storage.o", "board.o")
SRAM_BYTES = 2048


# the fixtures firmware (the build) and avr (its .hex under kmz_simavr) are conftest.py's


def test_identify_advertises_the_sizes_set_at_build_time(avr: Simavr) -> None:
    with open_board(avr.port) as board:
        assert board.info.max_payload == 140
        assert board.info.cal_capacity == 464  # two slots of 16 + 464 bytes in 1 KiB, with the boot log


def test_board_suite_passes_on_the_atmega328p(avr: Simavr) -> None:
    """After `heading --count 2` left its loop's compensation currents set, and after a stream host was killed, the
    suite still passes (issue 30)."""
    heading_run(avr.port)
    assert_suite_passes(avr.port, *EMULATOR_SUITE_TIMING)
    stream_stopped_by(avr.port, signal.SIGKILL)  # a stream host killed mid-stream: the board left streaming
    assert_suite_passes(avr.port, "-k", STATE_TESTS, *EMULATOR_SUITE_TIMING)


def test_calibration_record_in_both_eeprom_slots(avr: Simavr) -> None:
    # PROTOCOL.md R6-busy R6-busy-requests
    record = bytes((i * 53 + 7) & 0xFF for i in range(352))  # a full calibration record's size
    with open_board(avr.port) as board:
        before = board.cal_info().generation
        assert board.cal_write(record, 0x7FF1) == before + 1
        assert board.cal_write(record[::-1], 0x7FF2) == before + 2  # the other slot
        assert board.cal_read() == (0x7FF2, record[::-1])
        info = board.cal_info()
        assert info.slot is not None and info.capacity == 464
        board.cal_erase()
        assert board.cal_read() is None


def test_a_format_3_record_fits_the_smallest_slot_and_reads_back_through_the_cli(avr: Simavr, capsys) -> None:
    """PROTOCOL.md §5.1: 388 bytes, within this part's cal_capacity of 464, the largest record the host writes."""
    from bench.cli import main
    from firmware_protocol.calibration import CalibrationRecord
    with open_board(avr.port) as board:
        record = CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, -2.0), matrix=((1.0, 0.0), (0.0, 1.0)),
                                   field_strength=18.75, board_serial=board.info.serial_number,
                                   measurement_mode="feedback", calibration_temperature_c=25.0,
                                   coil_tempco_x_pct_per_k=0.0104, coil_tempco_y_pct_per_k=0.0096)
        data = record.pack()
        assert len(data) == 388 <= board.info.cal_capacity
        board.cal_write(data, record.format)
        assert board.cal_read() == (3, data)
    capsys.readouterr()
    assert main(["cal", "show", "--port", avr.port, "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["format"] == 3 and shown["storage"]["length"] == 388
    assert (shown["coil_tempco_x_pct_per_k"], shown["coil_tempco_y_pct_per_k"]) == (0.0104, 0.0096)
    with open_board(avr.port) as board:
        board.cal_erase()


def test_stream_every_sample_sent_or_counted(avr: Simavr) -> None:
    with open_board(avr.port) as board:
        board.start_stream(flip=True, period_us=0)
        frames = []
        for _ in range(10):
            frames += board.stream_frames(0.05)
        sent, dropped = board.stop_stream()
        while sum(f.sample_count for f in frames) < sent:
            more = board.stream_frames(1.0)
            assert more, "the samples STREAM_STOP counted as sent did not all arrive"
            frames += more
    counters = np.concatenate([np.arange(f.first_counter, f.first_counter + f.sample_count) for f in frames])
    assert len(counters) == sent
    assert (np.diff(counters) - 1).sum() <= dropped
    assert counters[-1] + 1 <= sent + dropped


def test_conformance_checks_pass(avr: Simavr) -> None:
    """``compass-bench conformance`` (issue 17), the calibration and RESET checks included."""
    result = subprocess.run([sys.executable, "-m", "bench.cli", "conformance", "--port", avr.port, "--destructive",
                             *EMULATOR_TIMING, "--json"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    checks = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    failed = [c for c in checks if c["result"] == "FAIL"]
    assert result.returncode == 0 and not failed, failed or result.stderr
    assert sum(c["result"] == "PASS" for c in checks) >= 20


def _twi_lines(avr: Simavr, *requests: str) -> list[str]:
    """PROTOCOL.md 7.7's lines straight to the runner's I2C master: the answer to each request."""
    import socket
    host, port = avr.i2c.removeprefix("i2c-tcp://").rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=5.0) as sock, sock.makefile("rw") as lines:
        assert lines.readline().strip() == "kmz-i2c 1"
        answers = []
        for request in requests:
            lines.write(request + "\n")
            lines.flush()
            answers.append(lines.readline().strip())
    return answers


def test_the_host_reaches_the_image_over_the_twi(avr: Simavr, capsys) -> None:
    """Item 8 of issue 33 on the very .hex: the part's TWI is the I2C target of PROTOCOL.md 7, with kmz_simavr's
    register-level TWI and its host-side master (i2c-tcp://). The board identifies as over serial, the flip offsets
    read over I2C are the runner's true ones, a wide register whose CRC-16 fails is NACKed on its PEC byte, and a
    one-byte write whose PEC alone fails is ACKed on the wire but not applied (the TWI sets a byte's ACK before the
    byte comes: PROTOCOL.md 7.2)."""
    from bench.cli import main
    from firmware_protocol.registers import crc8_smbus, encode_write
    described = json.loads(avr.command("describe").split(" ", 1)[1])
    before = avr.report()["i2c_transfers"]
    assert main(["info", "--port", avr.i2c, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["serial_number"] == "M328P-SIM-0001" and info["max_payload"] == 140
    assert main(["read", "--port", avr.i2c, "--json"]) == 0
    read = json.loads(capsys.readouterr().out)
    for axis, true_offset in zip("xy", described["offset_mv_per_v"], strict=False):
        assert read["axes"][axis]["offset_mv_per_v"] == pytest.approx(true_offset, abs=0.02)
    address, result_page, meas_config = 0x2C, 0x39, 0x24
    good = encode_write(address, result_page, b"\x03").hex()
    bad_pec = (encode_write(address, result_page, b"\x05")[:-1] + b"\x00").hex()
    wide = bytearray(encode_write(address, meas_config, b"\x03\x02\x00"))
    wide[-2] ^= 0x01  # the CRC-16's high byte: the target sees it fail before the PEC byte
    wide[-1] = crc8_smbus(bytes([address << 1]) + bytes(wide[:-1]))  # the PEC itself is good
    answers = _twi_lines(avr, f"W 2c {good}", f"W 2c {bad_pec}", "R 2c 39 2", f"W 2c {wide.hex()}", "R 2c 24 6")
    assert answers[:2] == ["A", "A"]
    assert answers[2].startswith("D 03")  # the page the good write set; the bad one was discarded
    assert answers[3] == "N"
    assert answers[4].startswith("D 030100")  # MEAS_CONFIG as `read` left it (x,y, averaging 1), not 3/2
    # a stream whose FIFO is read while samples convert, a calibration commit and a RESET, from TWI steps: the I2C
    # path's deepest stacks, which the memory budget below holds to its bound
    assert main(["stream", "--port", avr.i2c, "--period-us", "0", "--seconds", "0.3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["samples_received"] > 0
    record = bytes((i * 37 + 11) & 0xFF for i in range(48))
    with open_board(avr.i2c) as board:
        board.cal_write(record, 0x7F21)
        assert board.cal_read() == (0x7F21, record)
        board.cal_erase()
        boots = board.info.boot_counter
        board.reset()
        assert board.identify().boot_counter == boots + 1
    assert avr.report()["i2c_transfers"] - before > 20  # it went over the TWI, not around it


@pytest.mark.slow
def test_conformance_checks_pass_over_the_twi(firmware: Path) -> None:
    """The same .hex as an I2C target (issue 33, item 8): `compass-bench conformance --port i2c-tcp://...` against
    the part's TWI, which kmz_simavr models at register level with the runner as the host's I2C master (400 kHz,
    SCL held while TWINT is set). The register checks, the destructive storage and RESET checks and the FIFO
    streams run and pass; none of the parts' or the TWI's rules is broken (the runner's exit status). The part's
    clock runs at half the wall clock's rate (kmz_simavr -s 2; the checker's --time-scale 2 holds the
    answers to bounds twice as long): the 5 ms FIFO streams need a host that takes two transfers a sample and
    answers between checks within the FIFO's 12 samples, which a host sharing two cores with a team's test runs
    often did not at full rate (1 to 43 samples dropped in 3 of 4 runs at load 10). At half rate, load 7-9, 21 of
    26 runs passed; the others failed a FIFO stream check (samples dropped in stream_runs_and_stops, where seen).
    A third of the rate is too slow for the transcripts' wall-time windows (8 samples where 10 are wanted).
    This test also found a race in the firmware: stream_at_the_minimum_period counted one sample more than the
    STREAM_STOP reply (4 times in about 30 runs) when the interrupt deferred the FIFO_STOP while the main loop
    judged a stale step "plain", so the stop and its FIFO_STATUS ran inside the last sample's conversion; fixed
    in kmz_twi_deferred_plain (0 in 9 runs since). Slow tier: 6-14 s."""
    avr = Simavr(firmware, time_scale=2)
    try:
        result = subprocess.run([sys.executable, "-m", "bench.cli", "conformance", "--port", avr.i2c, "--destructive",
                                 "--time-scale", "2", "--json"], cwd=ROOT, capture_output=True, text=True, timeout=300)
        figures = avr.report()
    finally:
        status, err = avr.close()
    assert status == 0 and "violation" not in err, err
    checks = {c["check"]: c for c in (json.loads(line) for line in result.stdout.splitlines() if line.startswith("{"))}
    failed = [(c["check"], c["seen"]) for c in checks.values() if c["result"] == "FAIL"]
    assert result.returncode == 0 and not failed, failed or result.stderr
    passed = {name for name, c in checks.items() if c["result"] == "PASS"}
    assert {"i2c_registers", "calibration_storage", "reset", "stream_runs_and_stops",
            "stream_at_the_minimum_period", "identify"} <= passed
    assert len(passed) >= 18
    assert figures["i2c_transfers"] > 300  # it went over the TWI, not around it
    section = sizes(firmware / "kmz_atmega328p.elf", "avr-size")  # the I2C checks' stack, held to the same bound
    static = section.get(".data", 0) + section[".bss"]
    assert static + figures["stack_used_bytes"] <= memory_bounds("atmega328p")["static_plus_stack_bytes"]


def test_memory_budget_of_the_atmega328p(avr: Simavr, firmware) -> None:
    """Static RAM plus the measured worst stack (after the tests above ran) held to firmware_protocol/c/memory.json's
    bounds, within the 2 KiB; the high-water mark survives a RESET (no repainting after it).
    avr-gcc 5.4 gives no call graph, so no static path bound: the largest frames are recorded instead."""
    elf = firmware / "kmz_atmega328p.elf"
    section = sizes(elf, "avr-size")
    static = section.get(".data", 0) + section[".bss"]
    portable = symbol_sizes(elf, "avr-nm")["board"][1] + sum(
        size for obj in PORTABLE_OBJECTS for _, size in symbol_sizes(firmware / obj, "avr-nm").values())
    before_reset = avr.report()["stack_used_bytes"]
    with open_board(avr.port) as board:
        board.reset()
    stack = avr.report()["stack_used_bytes"]
    assert stack >= before_reset  # the peak of the boot before the RESET is not hidden
    frames = largest_stack_frames(firmware)
    figures = {"port": "atmega328p", "max_payload": 140, "static_ram_bytes": static,
               "portable_static_ram_bytes": portable, "stack_high_water_bytes": stack,
               "static_plus_stack_bytes": static + stack, "largest_stack_frames": frames,
               "largest_stack_frame_bytes": frames[0][1], "flash_bytes": section[".text"] + section.get(".data", 0)}
    budget = json.dumps(figures)
    print(budget)
    (firmware / "budget.json").write_text(budget + "\n")  # .ci/run prints it; tools.gen_memory_budget records it
    assert not over_bounds(figures, memory_bounds("atmega328p"))
    assert static + stack < SRAM_BYTES


def test_a_power_cut_right_after_the_commit_is_reported_keeps_the_record(firmware, tmp_path: Path) -> None:
    """PROTOCOL.md §6 [R6-busy-commit] on the part whose EEPROM takes 3.4 ms a byte: the COMMIT reply leaves
    while the header is still queued, and the board answers BUSY until it is written; the first non-BUSY
    CAL_INFO reports the record committed, and a power cut right after it keeps that record. A cut right
    after the COMMIT reply may keep either record, never neither (§5)."""
    from firmware_protocol import messages as m
    from firmware_protocol.crc import crc16_ccitt_false
    old, new = bytes(range(7, 207)), bytes((i * 31 + 5) & 0xFF for i in range(300))
    eeprom = tmp_path / "eeprom.bin"
    kept = {}
    for cut_after in ("commit_reply", "first_not_busy_cal_info"):
        avr = Simavr(firmware, eeprom=eeprom)
        try:
            with open_board(avr.port) as board:
                board.cal_write(old, 0x7F01)
                t = board.transport
                t.request(m.CalWriteBegin(len(new), crc16_ccitt_false(new), 0x7F02), idempotent=True, work_s=1.0)
                for offset in range(0, len(new), 128):
                    t.request(m.CalWriteData(offset, new[offset:offset + 128]), idempotent=True, work_s=1.0)
                commit = t.request(m.CalWriteCommit(), idempotent=True, work_s=1.0).message
                assert isinstance(commit, m.CalWriteCommitReply)
                if cut_after == "first_not_busy_cal_info":
                    busy_before = t.stats.busy
                    # the first answer that is not BUSY (the transport resends the BUSY ones)
                    info = t.request(m.CalInfo(), idempotent=True, work_s=1.0).message
                    assert isinstance(info, m.CalInfoReply)
                    assert t.stats.busy > busy_before  # the header was still on its way: BUSY first
                    assert info.valid and info.generation == commit.generation
                    assert info.record_crc == crc16_ccitt_false(new)  # reported committed
        finally:
            avr.close()  # the power cut, right then
        avr = Simavr(firmware, eeprom=eeprom)
        try:
            with open_board(avr.port) as board:
                kept[cut_after] = board.cal_read()
                board.cal_erase()
        finally:
            avr.close()
    print("a cut right after the COMMIT reply kept", kept["commit_reply"] and hex(kept["commit_reply"][0]))
    assert kept["commit_reply"] in ((0x7F01, old), (0x7F02, new))  # taken, not yet committed: either, never neither
    assert kept["first_not_busy_cal_info"] == (0x7F02, new)  # reported committed: kept


def test_the_i2c_register_file_holds_no_frame_on_the_stack(firmware) -> None:
    """Issue 33: kmz_i2c_read had a 2,112-byte frame on a part whose stack is 2 KiB. Every function of i2c.c
    (compiled by this port with its toolchain) now keeps less than one frame buffer (140 + 11 bytes) on the stack."""
    frames = object_frames(firmware, "i2c")
    assert frames["kmz_i2c_read"] and frames["kmz_i2c_write"]
    assert max(frames.values()) < 140 + 11, frames


def test_the_station_calibrates_the_avr_image_on_a_simulated_grbl(firmware, tmp_path: Path, capsys) -> None:
    """Issue 33, item 4: `mock --grbl-for` turns the runner's board through its control endpoint, the whole
    station calibrates the AVR image to PASS over the two ptys, and then `heading --count 3` at eight angles
    set through that endpoint is within 0.2 deg of each (the runner's default board: typical offsets,
    sensitivities and noise). The table is fast (3600 deg/s), so the station's turns end before it measures."""
    import json

    from bench.cli import main
    from tests.bench.cli.test_cli import mock_process
    avr = Simavr(firmware)
    try:
        assert avr.command("set heading_deg 0") == "ok"  # the fixture mounted at 0: GRBL's 0 is north
        with mock_process("--grbl-for", avr.control, "--grbl-speed", "3600", "--grbl-accel", "36000") as lines:
            grbl = lines[0]
            capsys.readouterr()
            code = main(["calibrate", "--port", avr.port, "--stage", f"grbl:{grbl}", "--db",
                         f"sqlite:///{tmp_path / 'r.sqlite'}", "--out", str(tmp_path), "--json"])
            out = capsys.readouterr().out
            assert code == 0, out[-2000:]
            run = json.loads(out[out.index("{"):])
            assert run["verdict"] == "PASS", run
        # issue 30: the suite's tests that read levels pass however the station left the part (R9.2-starting-state)
        assert_suite_passes(avr.port, "-k", STATE_TESTS, *EMULATOR_SUITE_TIMING)
        errors = []
        for angle in (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0):
            assert avr.command(f"set heading_deg {angle!r}") == "ok"
            capsys.readouterr()
            assert main(["--json", "heading", "--port", avr.port, "--count", "3"]) == 0
            readings = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
            assert len(readings) == 3 and all(r["calibration"] == "board" for r in readings)
            errors += [(r["heading_deg"] - angle + 180.0) % 360.0 - 180.0 for r in readings]
        assert max(abs(e) for e in errors) < 0.2, errors
    finally:
        status, err = avr.close()
    assert status == 0 and "violation" not in err, err
