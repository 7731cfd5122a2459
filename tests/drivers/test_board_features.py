"""Streaming and calibration storage through the driver, against the simulated board."""

from __future__ import annotations

import math

import pytest

from drivers import CompassError, DeviceError
from firmware_protocol import messages as m
from firmware_protocol import storage
from tests.conftest import open_sim


def test_stream_delivers_consecutive_samples_with_their_counter(clock, link) -> None:
    board, sim = open_sim("mock://?profile=ideal&heading_deg=10", clock=clock, link=link)
    config = board.start_stream(flip=True, averaging=1, period_us=2000)
    assert config.period_us == 2000 and config.sample_size == 18
    clock.sleep(1.0)
    frames = board.stream_frames(timeout_s=0.1)
    sent, dropped = board.stop_stream()
    frames += board.stream_frames(timeout_s=0.0)
    # ideal board at heading 10: Hx = 48 A/m cos 67 deg cos 10 deg = 18.47 A/m, at 32768 codes per A/m
    # (tests/test_oracle.py: 24 bits, gain 100, 16 (mV/V)/(kA/m) at 5 V)
    x_code = 48.0 * math.cos(math.radians(67.0)) * math.cos(math.radians(10.0)) * 32768.0
    counters = []
    for frame in frames:
        counters += range(frame.first_counter, frame.first_counter + frame.sample_count)
        for levels, centi_c in frame.samples():
            assert levels[0] == -levels[1] == pytest.approx(x_code, abs=1.0)  # x: SET and RESET, no offset
            assert centi_c == 2500
    assert counters == list(range(len(counters)))
    assert len(counters) == sent == pytest.approx(500, abs=2) and dropped == 0


def test_stream_loss_is_visible_and_counted(clock, link) -> None:
    board, sim = open_sim("mock://?profile=ideal&tx_buffer_bytes=4096", clock=clock, link=link)
    board.start_stream(flip=False, averaging=1, period_us=100)
    clock.sleep(2.0)  # the host does not read for 2 s: the board's buffer overflows
    frames = board.stream_frames(timeout_s=0.1)
    for _ in range(10):  # then it keeps up again
        clock.sleep(0.01)
        frames += board.stream_frames(timeout_s=0.1)
    sent, dropped = board.stop_stream()
    frames += board.stream_frames(timeout_s=0.0)
    received = sum(f.sample_count for f in frames)
    assert dropped > 0 and received == sent
    last = frames[-1]
    gaps = (last.first_counter + last.sample_count) - received
    assert gaps == dropped == last.dropped_total


def test_commands_that_disturb_a_stream_are_refused(clock, link) -> None:
    board, _ = open_sim("mock://?profile=ideal", clock=clock, link=link)
    board.start_stream()
    with pytest.raises(DeviceError, match="STREAMING"):
        board.read_raw()
    assert board.read_temperature_c() == 25.0  # harmless requests are served between samples
    board.stop_stream()
    board.read_raw()


def test_calibration_write_read_erase_and_generations(clock, link) -> None:
    board, sim = open_sim("mock://?profile=ideal", clock=clock, link=link)
    assert board.cal_read() is None
    record = bytes(range(256)) * 3  # 768 bytes: two chunks, zeros included
    assert board.cal_write(record, record_format=1) == 1
    assert board.cal_read() == (1, record)
    assert board.cal_write(b"second", record_format=2) == 2
    info = board.cal_info()
    assert info.valid and info.generation == 2 and info.slot == 1
    image = sim.nvm.read(0, storage.STORAGE_SIZE)
    assert storage.parse_slot(image, 0) is None  # the older copy was retired after the commit
    assert image[storage.SLOT_HEADER_SIZE:storage.SLOT_HEADER_SIZE + 16] == record[:16]  # retired, not erased
    board.cal_erase()
    assert board.cal_read() is None


def test_calibration_record_too_large_is_refused_before_writing(clock, link) -> None:
    board, _ = open_sim("mock://?profile=ideal", clock=clock, link=link)
    requests = board.transport.stats.requests
    with pytest.raises(CompassError, match=r"2000 bytes; this board holds 1\.\.1008") as refused:
        board.cal_write(bytes(2000), record_format=1)
    assert type(refused.value) is CompassError  # the host's refusal, not the board's (DeviceError) or a link's
    assert board.transport.stats.requests == requests  # nothing was sent
    assert board.cal_read() is None


def test_commit_with_a_wrong_crc_keeps_the_old_record(clock, link) -> None:
    board, sim = open_sim("mock://?profile=ideal", clock=clock, link=link)
    board.cal_write(b"good", record_format=1)
    t = board.transport
    t.request(m.CalWriteBegin(4, 0x1234, 1), idempotent=False)
    t.request(m.CalWriteData(0, b"evil"), idempotent=True)
    with pytest.raises(DeviceError, match="CRC_MISMATCH"):
        t.request(m.CalWriteCommit(), idempotent=False)
    assert board.cal_read() == (1, b"good")


@pytest.mark.parametrize("baud", [9600, 115200])
def test_ping_round_trip_is_the_echo_on_the_line(clock, baud: int) -> None:
    board, _ = open_sim(f"mock://?line_baud={baud}", clock=clock)
    # the echo frame (PROTOCOL.md §2): 7 header + 3 payload + 2 CRC = 12 bytes, COBS adds 1, the delimiter 1:
    # 14 bytes of 10 bits (8N1): 14.583 ms at 9600 baud, 1.215 ms at 115200
    line_s = 14 * 10 / baud
    rtt = board.ping(b"\x00\x01\x00")
    assert line_s <= rtt <= line_s + 1e-3  # the line time, plus at most a millisecond of the board's work
