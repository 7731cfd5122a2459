"""The simulator starts every answer within PROTOCOL.md 6's 20 ms plus the work asked for (R6-answer-time),
measured on its simulated clock: the bound is the spec's, the work is worked out here from IDENTIFY's figures."""

from __future__ import annotations

import pytest

from drivers import ManualClock
from firmware_protocol.messages import Axis, Polarity, SequenceOp, SequenceStep
from tests.conftest import open_sim

BAUD = 115200  # the simulator's line (PROTOCOL.md 6's default), 10 bits a byte
ANSWER_S = 0.020


def _line_s(n_bytes: int) -> float:
    return n_bytes * 10 / BAUD


@pytest.mark.parametrize("averaging", [1, 64, 1000])
def test_read_raw_and_a_sequence_answer_within_20_ms_plus_their_work(averaging: int) -> None:
    """R6-answer-time: conversions (axes x averaging x conversion_time_us) and flip settling are the work."""
    clock = ManualClock()
    board, _ = open_sim("mock://?profile=typical", clock=clock)
    with board:
        info = board.info
        conversion_s = info.conversion_time_us * 1e-6
        start = clock.monotonic()
        board.read_raw((Axis.X, Axis.Y), averaging=averaging)
        work = 2 * averaging * conversion_s
        assert clock.monotonic() - start <= ANSWER_S + work + _line_s(2 * 40)
        steps = [SequenceStep(SequenceOp.FLIP, Polarity.SET), SequenceStep(SequenceOp.SAMPLE, 3, averaging),
                 SequenceStep(SequenceOp.FLIP, Polarity.RESET), SequenceStep(SequenceOp.SAMPLE, 3, averaging)]
        start = clock.monotonic()
        board.run_sequence(steps, repeat=2)
        work = 2 * (2 * (2 * averaging * conversion_s + info.flip_settle_us * 1e-6))
        assert clock.monotonic() - start <= ANSWER_S + work + _line_s(2 * 80)
