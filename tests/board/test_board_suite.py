"""Board-level tests for any compass board: the simulator by default, a real one with --compass-port.

They use only the protocol and physics every KMZ52 board shares; tests that need the
simulator's truth are marked and skip on a real board.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.algorithms.conditioning import flip_signal
from firmware_protocol import PROTOCOL_VERSIONS
from firmware_protocol.messages import Axis, Polarity, SequenceOp, SequenceStep

from .. import oracle


def test_identify(compass_board) -> None:
    info = compass_board.info
    assert info.protocol_version in PROTOCOL_VERSIONS
    assert {Axis.X, Axis.Y} <= set(info.axes)
    assert info.serial_number and 8 <= info.adc_bits <= 24 and info.dac_bits >= 8


def test_ping_echoes(compass_board) -> None:
    assert compass_board.ping(b"\x00compass\x00") < 1.0


def test_flip_reverses_the_signal_and_keeps_the_offset(compass_board) -> None:
    n = compass_board.clamp_averaging(16)  # a small board may average less (PROTOCOL.md §4.5)
    compass_board.flip(Polarity.SET)
    up = np.array(compass_board.read_raw(averaging=n).level_code)
    compass_board.flip(Polarity.RESET)
    down = np.array(compass_board.read_raw(averaging=n).level_code)
    signal, offset = flip_signal(up, down)
    r = compass_board.read_flipped(averaging=n)
    lsb_per_16_bit_lsb = 2 ** max(0, compass_board.info.adc_bits - 16)  # 20 codes of a 16-bit ADC, in this one's
    assert np.allclose(flip_signal(r.set_code, r.reset_code)[1], offset, atol=20 * lsb_per_16_bit_lsb)  # it stays
    assert np.max(np.abs(signal)) > 100  # the earth field is visible in some axis


def test_compensation_current_moves_the_signal(compass_board) -> None:
    info = compass_board.info
    base = flip_signal(*_pair(compass_board))[0]
    compass_board.set_compensation_ma(Axis.X, 0.5)
    moved = flip_signal(*_pair(compass_board))[0]
    compass_board.set_compensation(Axis.X, 0)
    field = info.coil_field_factor_a_per_m_per_ma[0] * 0.5  # eq. 9: the board's field factor times 0.5 mA
    expected = oracle.Board.nominal(info).signal_codes(0, field)  # Table 1's typical sensitivity
    assert (moved[0] - base[0]) == pytest.approx(expected, rel=0.3)  # within the sensitivity tolerance
    assert compass_board.get_state().dac_codes[0] == 0


def _pair(board):
    r = board.read_flipped(averaging=board.clamp_averaging(16))
    return r.set_code, r.reset_code


def test_levels_are_inside_the_adc_range(compass_board) -> None:
    r = compass_board.read_raw(averaging=4)
    assert not r.clipped
    assert max(abs(c) for c in r.level_code) < compass_board.info.adc_max_code


def test_measurement_sequence_returns_every_sample(compass_board) -> None:
    mask = sum(a.bit for a in compass_board.info.axes)
    steps = [SequenceStep(SequenceOp.FLIP, Polarity.SET), SequenceStep(SequenceOp.SAMPLE, mask, 2),
             SequenceStep(SequenceOp.FLIP, Polarity.RESET), SequenceStep(SequenceOp.SAMPLE, mask, 2)]
    reply = compass_board.run_sequence(steps, repeat=3)
    assert len(reply.samples) == 6
    assert [s.polarity for s in reply.samples] == [1, 2] * 3


def test_stream_counter_is_continuous(compass_board) -> None:
    compass_board.start_stream(flip=True, period_us=2000)
    compass_board.clock.sleep(0.3)
    result = compass_board.read_stream_batch(0.2)
    _, dropped = compass_board.stop_stream()
    counters = np.concatenate([b.counter for b in result.batches]) if result.batches else np.array([])
    assert len(counters) > 10
    steps = np.diff(counters.astype(np.int64))
    assert np.all(steps >= 1)  # in order, never repeated
    assert (steps - 1).sum() <= dropped  # a gap is only ever a drop the board counted (a slow line, §4.9)


@pytest.mark.destructive
def test_calibration_storage_round_trip_keeps_what_was_there(compass_board) -> None:
    if not compass_board.info.calibration_storage:
        pytest.skip("the board has no calibration storage (IDENTIFY feature bit 2)")
    before = compass_board.cal_read()
    try:
        compass_board.cal_write(b"\x01\x00board-suite\x00\x02", record_format=0x7FFF)
        assert compass_board.cal_read() == (0x7FFF, b"\x01\x00board-suite\x00\x02")
    finally:
        if before is None:
            compass_board.cal_erase()
        else:
            compass_board.cal_write(before[1], before[0])
    assert compass_board.cal_read() == before


@pytest.mark.destructive
def test_reset_is_detected(compass_board) -> None:
    boot = compass_board.info.boot_counter
    compass_board.reset()
    assert compass_board.info.boot_counter == boot + 1
    compass_board.read_raw()


@pytest.mark.needs_simulator_truth
def test_flipped_field_matches_the_truth(compass_board, compass_simulation) -> None:
    r = compass_board.read_flipped(averaging=compass_board.clamp_averaging(64))
    signal, _ = flip_signal(r.set_code, r.reset_code)
    truth = oracle.true_board(compass_simulation)
    sensed = oracle.field_along_sensors(compass_simulation)
    for i in range(2):
        assert signal[i] / truth.codes_per_a_per_m(i) == pytest.approx(sensed[i], abs=0.05)


@pytest.mark.needs_stage
def test_heading_follows_the_stage(compass_board, compass_stage) -> None:
    from bench.procedures.measure import read_heading
    headings = []
    for angle in (0.0, 90.0, 180.0, 270.0):
        compass_stage.move_to(angle)
        headings.append(read_heading(compass_board, averaging=compass_board.clamp_averaging(16)).heading_deg)
    steps = np.diff(np.unwrap(np.radians(headings)))
    assert np.all(np.degrees(steps) > 45)  # clockwise, roughly a quarter turn each (uncalibrated)


def test_temperature_only_where_fitted(compass_board) -> None:
    from drivers import NotFittedError
    if compass_board.info.temperature:
        assert -60.0 < compass_board.read_temperature_c() < 150.0
    else:
        with pytest.raises(NotFittedError, match="no temperature sensor"):
            compass_board.read_temperature_c()


_load_transcripts = __import__("bench.integrations.conformance", fromlist=["x"]).load_transcripts


@pytest.mark.parametrize("check", [t["name"] for t in _load_transcripts()
                                   if not t["destructive"]])
def test_conformance_read_only(compass_board, compass_answer_timing, check: str) -> None:
    """PROTOCOL.md's transcripts that leave the board as it was (compass-bench conformance, without --destructive)."""
    from bench.integrations.conformance import load_transcripts, run_conformance
    transcript = [t for t in load_transcripts() if t["name"] == check]
    (result,) = run_conformance(compass_board, transcripts=transcript, timing=compass_answer_timing)
    if result.result == "SKIPPED":
        pytest.skip(result.seen)
    assert result.result == "PASS", result.seen


@pytest.mark.destructive
@pytest.mark.parametrize("check", [t["name"] for t in _load_transcripts()
                                   if t["destructive"]])
def test_conformance_destructive(compass_board, compass_answer_timing, check: str) -> None:
    """The transcripts that write the calibration storage or RESET the board; its calibration is put back."""
    from bench.integrations.conformance import load_transcripts, run_conformance
    transcript = [t for t in load_transcripts() if t["name"] == check]
    (result,) = run_conformance(compass_board, destructive=True, transcripts=transcript,
                                timing=compass_answer_timing)
    if result.result == "SKIPPED":
        pytest.skip(result.seen)
    assert result.result == "PASS", result.seen
