"""The simulated stage: turns an in-process simulated board (a turntable, or a hand that tilts too)."""

from __future__ import annotations

from .firmware import SimulatedBoard


class SimulatedStage:
    """A stage (drivers.stage.Stage, kept structurally: mocks never import drivers) that sets the simulated
    board's heading, pitch and roll at once: it reports no position and has nothing to stop."""

    supports_tilt = True
    reports_position_in_motion = False
    has_work_offset = False
    connected = True
    moving = False
    position_deg: float | None = None

    def __init__(self, board: SimulatedBoard, settle_s: float = 0.0) -> None:
        self.board = board
        self.settle_s = settle_s
        self.moves = 0

    def move_to(self, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> None:
        self.board.set_runtime("heading_deg", float(heading_deg) % 360.0)
        self.board.set_runtime("pitch_deg", float(pitch_deg))
        self.board.set_runtime("roll_deg", float(roll_deg))
        self.moves += 1
        if self.settle_s:
            self.board.clock.sleep(self.settle_s)

    def connect(self) -> None:
        pass

    def travel_window(self) -> None:
        return None

    def stop(self) -> None:
        pass  # each move is done when move_to returns

    def close(self) -> None:
        pass
