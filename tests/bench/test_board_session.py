"""Per-board state lives in the board's session (bench.procedures.measure.BoardSession), not in module globals:
a held board reuses its trusted flip offset, a board opened anew starts afresh, two boards never share one."""

from __future__ import annotations

from bench.procedures import measure
from bench.procedures.measure import BoardSession, feedback_tracker, read_field, session_of, temperature_moved
from drivers import ManualClock, open_board
from tests.conftest import open_sim

PORT = "mock://?profile=typical&seed=4"


def _flip_requests(board, read) -> int:
    before = board.transport.stats.requests
    read()
    return board.transport.stats.requests - before


def test_a_held_board_reuses_its_reference_and_a_board_opened_anew_starts_afresh() -> None:
    board, sim = open_sim(PORT)
    # _trusted_pair's rule: without a trusted offset two flip pairs are taken, with one a single pair
    first = _flip_requests(board, lambda: read_field(board))
    again = _flip_requests(board, lambda: read_field(board))
    assert first > again > 0
    session = session_of(board)
    assert isinstance(session, BoardSession) and board.session is session and session.offsets
    other = open_board(PORT, clock=ManualClock())  # another board object: its own session, empty
    assert session_of(other) is not session and not session_of(other).offsets
    assert _flip_requests(other, lambda: read_field(other)) == first
    temperature_moved(board)  # a chamber step: the reference is taken afresh
    assert not session.offsets
    assert _flip_requests(board, lambda: read_field(board)) == first
    other.close()


def test_the_feedback_loop_is_the_sessions_and_no_module_keeps_boards() -> None:
    board, _ = open_sim("mock://?profile=typical&seed=5")
    assert session_of(board).feedback is None
    tracker = feedback_tracker(board)
    assert feedback_tracker(board) is tracker and session_of(board).feedback is tracker
    assert not [name for name, value in vars(measure).items() if type(value).__name__ == "WeakKeyDictionary"]
