"""Calibration writes that report what happened (issue 16, PROTOCOL.md §3.3): after a lost reply to
COMMIT or an interrupted write the host asks CAL_INFO."""

from __future__ import annotations

import pytest

from drivers import CompassTimeoutError
from drivers.board import CalNotWrittenError
from firmware_protocol import messages as m
from tests.conftest import open_sim

RECORD_A, RECORD_B = bytes(range(200)), bytes(reversed(range(200)))


def _drop_commit(board, *, after_board_ran: bool, times: int) -> dict:
    """COMMIT's reply lost (the board committed) or COMMIT itself lost (it did not), ``times`` times."""
    real = board.transport.request
    seen = {"n": 0}

    def request(message, **kw):
        if isinstance(message, m.CalWriteCommit) and seen["n"] < times:
            seen["n"] += 1
            if after_board_ran:
                real(message, **kw)
            raise CompassTimeoutError("no reply (dropped by the test)", port=board.port, command="CAL_WRITE_COMMIT")
        return real(message, **kw)

    board.transport.request = request
    return seen


def test_a_lost_commit_reply_is_reported_written_with_its_generation() -> None:
    # PROTOCOL.md R3.3-commit-unknown
    board, _ = open_sim("mock://?profile=ideal")
    assert board.cal_write(RECORD_A, 2) == 1
    _drop_commit(board, after_board_ran=True, times=1)
    assert board.cal_write(RECORD_B, 2) == 2  # CAL_INFO: valid, generation 1 + 1, our length and CRC
    assert board.cal_read() == (2, RECORD_B)


def test_a_lost_commit_is_written_again_from_begin() -> None:
    board, _ = open_sim("mock://?profile=ideal")
    seen = _drop_commit(board, after_board_ran=False, times=1)
    assert board.cal_write(RECORD_A, 2) == 1 and seen["n"] == 1
    assert board.cal_read() == (2, RECORD_A)


def test_a_write_that_never_takes_says_the_old_record_is_intact() -> None:
    board, _ = open_sim("mock://?profile=ideal")
    assert board.cal_write(RECORD_A, 2) == 1
    _drop_commit(board, after_board_ran=False, times=99)
    with pytest.raises(CalNotWrittenError, match=r"not written: the old record \(generation 1\) is intact"):
        board.cal_write(RECORD_B, 2)
    assert board.cal_read() == (2, RECORD_A)


@pytest.mark.parametrize("fault", ["stall_ms=400", "reset_every=7"])
def test_writes_through_a_stalling_or_resetting_board(fault: str) -> None:
    board, _ = open_sim(f"mock://?profile=ideal&{fault}")
    assert board.cal_write(RECORD_A, 2) >= 1
    assert board.cal_read() == (2, RECORD_A)
