"""Streaming at wire speed: batch decoding equals the incremental decoder, pacing, loss accounting."""

from __future__ import annotations

import io
import json
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.cli import main
from bench.procedures.streaming import record_stream
from firmware_protocol import messages as m
from firmware_protocol.batch import decode_stream_buffer
from firmware_protocol.framing import Frame, FrameDecoder
from tests import oracle
from tests.conftest import open_sim


def _frames(n: int, mask: int = 0x03, flags: int = int(m.StreamFlag.FLIP), seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    size = m.stream_sample_size(mask, flags)
    out, counter = [], 0
    for i in range(n):
        count = int(rng.integers(1, m.stream_samples_per_frame(mask, flags) + 1))
        data = rng.integers(0, 256, count * size, dtype=np.uint8).tobytes()
        out.append(m.encode_message(m.StreamData(counter, count, mask, flags, i, data), i))
        counter += count
    return out


def _incremental(wire: bytes) -> list[tuple[int, tuple, int]]:
    """(counter, levels, temperature) of every sample, the slow and obvious way."""
    out = []
    for item in FrameDecoder().feed(wire):
        if isinstance(item, Frame) and item.msg_type == m.MessageType.STREAM_DATA:
            try:
                msg = m.decode_message(item)
            except m.MessageError:
                continue
            for i, (levels, t) in enumerate(msg.samples()):
                out.append((msg.first_counter + i, levels, t))
    return out


def _batch(wire: bytes, chunk: int | None = None) -> list[tuple[int, tuple, int]]:
    out, carry = [], b""
    pieces = [wire] if chunk is None else [wire[i:i + chunk] for i in range(0, len(wire), chunk)]
    for piece in pieces:
        result = decode_stream_buffer(piece, carry=carry)
        carry = result.rest
        for b in result.batches:
            out += [(int(c), tuple(int(v) for v in lv), int(t)) for c, lv, t in
                    zip(b.counter, b.levels, b.temperature_centi_c)]
    return sorted(out)


def test_batch_equals_incremental_on_clean_bytes() -> None:
    wire = b"".join(_frames(300))
    assert _batch(wire) == sorted(_incremental(wire))
    assert _batch(wire, chunk=777) == sorted(_incremental(wire))


@pytest.mark.parametrize("seed", range(5))
def test_batch_equals_incremental_with_garbage(seed: int) -> None:
    rng = random.Random(seed)
    frames = _frames(120, seed=seed) + _frames(30, mask=0x07, flags=0, seed=seed + 100)
    rng.shuffle(frames)
    wire = bytearray()
    for f in frames:
        if rng.random() < 0.2:
            wire += bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
        wire += f
    for _ in range(30):
        wire[rng.randrange(len(wire))] ^= 1 << rng.randrange(8)
    wire += m.encode_message(m.PingReply(b"\x00x"), 5)  # a non-stream frame among them
    assert _batch(bytes(wire)) == sorted(_incremental(bytes(wire)))


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=3000))
def test_batch_decoder_never_raises_and_agrees_on_noise(noise: bytes) -> None:
    wire = noise + b"".join(_frames(3)) + noise
    assert _batch(wire) == sorted(_incremental(wire))


def test_pacing_follows_the_baud_rate(clock) -> None:
    board, sim = open_sim("mock://?profile=ideal&line_baud=115200&tx_buffer_bytes=4096", clock=clock)
    start = clock.monotonic()
    board.start_stream(period_us=500)  # 2000 samples/s: more than 115200 baud carries
    total = 0
    bytes0 = board.transport.bytes_in
    for _ in range(40):
        clock.sleep(0.05)
        total += board.read_stream_batch(0.01).samples
    elapsed = clock.monotonic() - start
    rate_bytes = (board.transport.bytes_in - bytes0) / elapsed
    assert rate_bytes <= 11520 * 1.02  # never faster than the UART
    assert rate_bytes >= 11520 * 0.85
    sent, dropped = board.stop_stream()
    assert dropped > 0  # the line cannot carry them all: the ring buffer overflowed, and says so


def test_record_stream_counts_loss_against_the_boards_drops(clock) -> None:
    board, sim = open_sim("mock://?profile=typical&tx_buffer_bytes=2048&line_baud=115200", clock=clock)
    out = io.StringIO()
    report = record_stream(board, 2.0, csv=out, period_us=300)
    assert report.samples_lost == report.board_dropped > 0
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("counter,x_set_code,x_reset_code") and len(lines) == report.samples_received + 1
    fields = [float(line.split(",")[-2]) for line in lines[1:50]]
    expected = oracle.host_field_a_per_m(oracle.true_board(sim), oracle.Board.nominal(board.info), 0,
                                         oracle.field_along_sensors(sim)[0])
    assert np.mean(fields) == pytest.approx(expected, rel=0.02)


def _full_line_period_us(baud: int) -> int:
    per = m.stream_samples_per_frame(0x03, m.StreamFlag.FLIP)
    frame = m.encode_message(m.StreamData(0, per, 0x03, int(m.StreamFlag.FLIP), 0, bytes(per * 18)), 0)
    return int(1e6 * len(frame) / per / (baud / 10) * 1.02) + 1


@pytest.mark.parametrize("baud, seconds", [(115200, 5.0), (921600, 1.5),
                                           pytest.param(921600, 5.0, marks=pytest.mark.slow)])
def test_full_line_rate_without_loss_and_little_overhead(clock, baud: int, seconds: float) -> None:
    """5 simulated seconds at 115200 baud; at 921600 (eight times the samples to simulate) 1.5 s in the
    default run, 5 s in the slow tier."""
    board, _ = open_sim(f"mock://?profile=typical&line_baud={baud}&conversion_time_us=20&flip_settle_us=10",
                        clock=clock)
    report = record_stream(board, seconds, period_us=_full_line_period_us(baud))
    assert report.samples_lost == 0 == report.board_dropped
    assert report.samples_received == report.board_sent
    assert report.payload_bytes / report.wire_bytes >= 0.9
    assert report.wire_bytes / report.seconds >= 0.9 * baud / 10  # the line really was full


def test_record_stream_over_i2c(clock) -> None:
    board, _ = open_sim("mock://?profile=typical", clock=clock, link="i2c")
    report = record_stream(board, 3.0, period_us=2000)
    assert report.samples_lost == 0 == report.board_dropped
    assert report.samples_received == report.board_sent == pytest.approx(500 * report.seconds, abs=3)


def test_stream_command(tmp_path, capsys) -> None:
    csv_path = tmp_path / "s.csv"
    code = main(["stream", "--port", "mock://?profile=typical", "--seconds", "0.5", "--csv", str(csv_path),
                 "--json"])
    out = capsys.readouterr().out
    assert code == 0
    data = json.loads(out)
    assert data["samples_received"] > 100 and data["samples_lost"] == 0
    lines = csv_path.read_text().splitlines()
    assert data["mode"] == "feedback" and "# measurement_mode: feedback" in lines  # the board has coils
    assert len([line for line in lines if not line.startswith("#")]) == data["samples_received"] + 1
    code = main(["stream", "--port", "mock://", "--seconds", "0"])
    assert code == 2
