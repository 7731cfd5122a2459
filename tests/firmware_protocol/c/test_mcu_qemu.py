"""The C firmware on a Cortex-M3 (QEMU's lm3s6965evb), driven by the unchanged host.

The part paces its UART at 115200 baud itself (QEMU sends at once), so the line's limits are real:
a stream at the minimum period overruns while replies overtake it, and every sample it cannot send
is counted. The calibration flash is a RAM model that refuses anything but page erases and single
word programming. "In time" below means "answered without a host retry"; nothing here times anything.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from bench.cli import main
from drivers.board import open_board
from drivers.errors import DeviceError
from firmware_protocol import messages as m
from firmware_protocol.messages import ErrorCode
from tests.mcu_harness import (
    EMULATOR_SUITE_TIMING,
    EMULATOR_TIMING,
    ROOT,
    Qemu,
    build,
    largest_stack_frames,
    memory_bounds,
    need,
    object_frames,
    over_bounds,
    sizes,
    stop_and_drain,
    symbol_sizes,
    worst_call_path,
)
from tests.suite_runner import (
    STATE_TESTS,
    assert_suite_passes,
    heading_run,
    station_run,
    stream_stopped_by,
    turned_by,
)

BAUD = 115200
# The host's slack before a retry (PROTOCOL.md 6: 250 ms, configurable), widened for a loaded CI machine
# whose scheduler can hold QEMU or this process for longer than that. The board's own bound is far
# below it: a reply waits at most for the stream frame on the wire (1 KiB at 115200: 89 ms).
SLACK_S = 2.0
PORTABLE_OBJECTS = ("crc.o", "cobs.o", "frame.o", "storage.o", "board.o")


@pytest.fixture(scope="module")
def firmware(tmp_path_factory: pytest.TempPathFactory):
    need(("arm-none-eabi-gcc", "gcc-arm-none-eabi"), ("make", "make"))
    return build("lm3s6965", tmp_path_factory.mktemp("lm3s6965"))


@pytest.fixture(scope="module")
def qemu(firmware) -> Iterator[Qemu]:
    need(("qemu-system-arm", "qemu-system-arm"))
    machine = Qemu(firmware / "kmz_lm3s6965.elf")
    try:
        yield machine
    finally:
        machine.close()


def test_board_suite_passes_on_the_cortex_m3(qemu: Qemu) -> None:
    """After `heading --count 2` left its loop's compensation currents set, and after a stream host was killed, the
    suite still passes (issue 30)."""
    heading_run(qemu.port)
    assert_suite_passes(qemu.port, *EMULATOR_SUITE_TIMING)
    stream_stopped_by(qemu.port, signal.SIGKILL)  # a stream host killed mid-stream: the board left streaming
    assert_suite_passes(qemu.port, "-k", STATE_TESTS, *EMULATOR_SUITE_TIMING)


@pytest.mark.slow
def test_board_suite_passes_after_a_station_run_on_the_cortex_m3(qemu: Qemu, tmp_path) -> None:
    """Issue 30: a station run (calibrate to PASS, the default 36 steps, the part turned on its console by
    `mock --grbl-for`) and then the suite's tests that read levels. In the slow tier (30 s at load 10, 60 s at
    load 12 on this 2-core machine); the default run has the station run on the ATmega328P image and on the C host
    build."""
    def turn(heading_deg: float) -> None:
        assert qemu.console.command(f"heading {heading_deg!r}") == "ok"

    try:
        with turned_by(turn) as control:
            station_run(qemu.port, control, tmp_path, steps=36)
        with open_board(qemu.port, timeout_s=SLACK_S) as board:
            assert board.cal_info().valid  # the station wrote its calibration: the board is as a station leaves it
        assert_suite_passes(qemu.port, "-k", STATE_TESTS, *EMULATOR_SUITE_TIMING)
    finally:
        assert qemu.console.command("heading 0") == "ok"  # the module's other tests find the part as it booted
        with open_board(qemu.port, timeout_s=SLACK_S) as board:
            board.cal_erase()


def test_heading_follows_the_board_turned_on_the_console(qemu: Qemu, capsys) -> None:
    for heading in (30.0, 200.0):
        assert qemu.console.command(f"heading {heading}") == "ok"
        assert main(["heading", "--port", qemu.port, "--count", "2", "--json"]) == 0
        for line in capsys.readouterr().out.splitlines():
            # the emulated sensor: 18.75 A/m horizontal, 2400 codes; offsets cancelled by flipping
            assert json.loads(line)["heading_deg"] == pytest.approx(heading, abs=0.1)
    assert qemu.console.command("heading 0") == "ok"


def test_calibration_written_is_read_back_through_the_flash_rules(qemu: Qemu) -> None:
    record = bytes((i * 37 + 11) & 0xFF for i in range(353))  # odd length: the last word is padded
    with open_board(qemu.port, timeout_s=SLACK_S) as board:
        before = board.cal_info().generation
        for n in range(3):  # both slots, and a slot written again after its page was erased
            assert board.cal_write(record[n:], 0x7FF0 + n) == before + n + 1
            assert board.cal_read() == (0x7FF0 + n, record[n:])
        board.cal_erase()
        assert board.cal_read() is None
        assert board.transport.stats.retries == 0
    stats = dict(zip(*[iter(qemu.console.command("stats").split())] * 2))
    assert stats["flash_refused"] == "0"  # never a word programmed twice, never a partial page erased


def test_a_failing_flash_is_answered_storage_error_and_the_record_stays(qemu: Qemu) -> None:
    with open_board(qemu.port, timeout_s=SLACK_S) as board:
        board.cal_write(b"the record before", 0x7FFE)
        assert qemu.console.command("flash_fail 3") == "ok"  # the flash controller fails from its 4th call on
        with pytest.raises(DeviceError) as refused:
            board.cal_write(bytes(range(200)), 0x7FFD)
        assert refused.value.code == ErrorCode.STORAGE_ERROR
        assert qemu.console.command("flash_ok") == "ok"
        assert board.cal_read() == (0x7FFE, b"the record before")
        board.cal_erase()


def test_stream_at_the_minimum_period_overruns_the_line_and_counts_every_drop(qemu: Qemu) -> None:
    with open_board(qemu.port, timeout_s=SLACK_S) as board:
        config = board.start_stream(flip=True, period_us=0)
        # 2 axes, SET and RESET sums, temperature: 18 bytes a sample; a full frame of them on the line (the
        # codec's bytes of one; the board counts COBS's worst case, a few bytes more), 10 bits a byte, shared
        assert config.sample_size == 18
        per = config.samples_per_frame
        frame = m.encode_message(m.StreamData(1, per, 0x03, int(m.StreamFlag.FLIP), 1, b"\x55" * (per * 18)), 0x0101)
        line_us = len(frame) * 10 * 1e6 / (BAUD * per)
        assert line_us <= config.period_us <= math.ceil(line_us * 1.005)
        frames = []
        for i in range(60):  # replies overtake the queued stream frames, and take line time from it
            board.ping(bytes([i]) * 64)
            frames += board.stream_frames(0.0)
        retries = board.transport.stats.retries
        sent, dropped = stop_and_drain(board, frames)
        assert board.transport.stats.retries == retries  # STREAM_STOP answered at once, no host retry
    counters = np.concatenate([np.arange(f.first_counter, f.first_counter + f.sample_count) for f in frames])
    assert len(counters) == sent
    assert dropped > 0  # the line cannot carry it all
    assert counters[-1] + 1 <= sent + dropped  # every sample taken was sent or counted as dropped
    gaps = np.diff(counters) - 1
    assert gaps.sum() <= dropped  # every gap the host sees is a counted drop
    totals = [f.dropped_total for f in frames]
    assert totals == sorted(totals) and totals[-1] <= dropped


def test_a_stream_at_the_advertised_minimum_period_drops_nothing(qemu: Qemu) -> None:
    """Issue 33 item 5: what STREAM_START advertises (period 0: the minimum) the part sustains, with nothing else on
    the line (the tail STREAM_STOP cannot queue aside). A partly filled frame waits past its 20 ms while earlier
    frames are still going out (PROTOCOL.md R4.9-partial-frame); flushed at 20 ms regardless, frames of 13
    samples, not 56, spent 7 % of the line on their headers and CRCs, and the part dropped 3-12 % of its
    samples."""
    with open_board(qemu.port, timeout_s=SLACK_S) as board:
        config = board.start_stream(flip=True, period_us=0)
        frames: list[m.StreamData] = []
        while not frames or frames[-1].first_counter < 1000:  # 1.6 s of the part's time, 18 full frames' worth
            frames += board.stream_frames(0.05)
        sent, dropped = stop_and_drain(board, frames)
    assert frames[-1].dropped_total == 0  # none while streaming, over 1 000 samples and more
    counters = np.concatenate([np.arange(f.first_counter, f.first_counter + f.sample_count) for f in frames])
    assert np.array_equal(counters, np.arange(sent))  # every sample sent arrived, in order, none missing
    # STREAM_STOP's reply does not wait for the line (PROTOCOL.md 4.10): the frame being filled is dropped when
    # the queue still holds the one before it, so at most the samples of one frame beside a full queue
    assert dropped <= config.samples_per_frame


def test_reset_reboots_the_part_and_keeps_the_flash(qemu: Qemu) -> None:
    with open_board(qemu.port) as board:
        board.cal_write(b"kept across a reset", 0x7FFF)
        boot = board.info.boot_counter
        board.reset()
        assert board.info.boot_counter == boot + 1
        assert board.cal_read() == (0x7FFF, b"kept across a reset")
        board.cal_erase()
    stats = dict(zip(*[iter(qemu.console.command("stats").split())] * 2))
    assert int(stats["tx_bytes"]) < 4096  # the counters of a freshly booted part: the reset was a real one


def test_conformance_checks_pass(qemu: Qemu) -> None:
    """``compass-bench conformance`` (issue 17), the calibration and RESET checks included."""
    result = subprocess.run([sys.executable, "-m", "bench.cli", "conformance", "--port", qemu.port, "--destructive",
                             *EMULATOR_TIMING, "--json"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    checks = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    failed = [c for c in checks if c["result"] == "FAIL"]
    assert result.returncode == 0 and not failed, failed or result.stderr
    assert sum(c["result"] == "PASS" for c in checks) >= 20


def test_memory_budget_of_the_cortex_m3(qemu: Qemu, firmware) -> None:
    """Issue 19's budget with max_payload 1024 (after the tests above have run the deepest paths), held to
    firmware_protocol/c/memory.json's bounds; the high-water mark survives a RESET (it repaints the stack)."""
    elf = firmware / "kmz_lm3s6965.elf"
    section = sizes(elf, "arm-none-eabi-size")
    image_static = section.get(".data", 0) + section[".bss"]
    symbols = symbol_sizes(elf, "arm-none-eabi-nm")
    portable = symbols["board"][1] + sum(size for obj in PORTABLE_OBJECTS
                                         for size in (s for _, s in symbol_sizes(firmware / obj,
                                                                                "arm-none-eabi-nm").values()))
    before_reset = int(qemu.console.command("stack").split()[1])
    with open_board(qemu.port) as board:
        board.reset()
    stack = int(qemu.console.command("stack").split()[1])
    assert stack >= before_reset  # the peak of the boot before the RESET is not hidden by its repainting
    frames = largest_stack_frames(firmware)
    path_bytes, path = worst_call_path(firmware, handlers=("systick_handler", "uart0_handler"), elf=elf,
                                       tables={"kmz_board_execute": "commands"})
    figures = {"port": "lm3s6965", "max_payload": 1024, "static_ram_bytes": image_static,
               "portable_static_ram_bytes": portable, "stack_high_water_bytes": stack,
               "largest_stack_frames": frames, "largest_stack_frame_bytes": frames[0][1],
               "static_worst_path_bytes": path_bytes, "static_worst_path": [p.rsplit(":", 1)[-1] for p in path],
               "flash_bytes": section[".text"] + section.get(".data", 0)}
    budget = json.dumps(figures)
    print(budget)
    (firmware / "budget.json").write_text(budget + "\n")  # .ci/run prints it; tools.gen_memory_budget records it
    assert not over_bounds(figures, memory_bounds("lm3s6965"))
    assert stack <= path_bytes  # the measurement stays inside what the call graph allows


def test_the_i2c_register_file_holds_no_frame_on_the_stack(firmware) -> None:
    """Issue 33: kmz_i2c_read had a 2,112-byte frame on a part whose stack is 2 KiB. Every function of i2c.c
    (compiled by this port with its toolchain) now keeps less than one frame buffer (1024 + 11 bytes) on the stack."""
    frames = object_frames(firmware, "i2c")
    assert frames["kmz_i2c_read"] and frames["kmz_i2c_write"]
    assert max(frames.values()) < 1024 + 11, frames
