"""Turntables by name: ``mock`` (the in-process simulated stage), ``manual`` (the operator turns
the fixture when prompted), ``grbl:PORT`` (a GRBL 1.1 controller; the axis from --stage-axis),
``labgrid`` and plugins: the names are bench.station.registry's (docs/plugins.md)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any, TextIO

from bench.algorithms.direction import wrap_deg
from bench.station import registry
from bench.station.registry import Kind
from drivers import Clock, CompassBoard, CompassError, PortSpecError
from drivers.stage import Stage, TravelWindow


class StageError(CompassError):
    """The stage could not reach or confirm a position."""


class ManualStage:
    """The operator sets each angle and confirms; 'q' aborts the run.

    A :class:`drivers.stage.Stage` that reports no position (the operator's hand is not measured) and has
    nothing to stop: it moves only when the operator is asked."""

    supports_tilt = False
    reports_position_in_motion = False
    has_work_offset = False
    connected = True
    moving = False
    position_deg: float | None = None

    def __init__(self, prompt_stream: TextIO | None = None, answer_stream: TextIO | None = None) -> None:
        self.out = prompt_stream or sys.stderr
        self.inp = answer_stream or sys.stdin
        self.position: float | None = None  # the angle the operator last confirmed

    def move_to(self, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> None:
        if self.position is not None and abs(float(wrap_deg(heading_deg - self.position))) < 1e-9:
            return
        self.out.write(f"turn the fixture to {heading_deg % 360:.1f} deg, then press Enter (q aborts): ")
        self.out.flush()
        answer = self.inp.readline()
        if answer == "" or answer.strip().lower() in ("q", "quit", "abort"):
            raise StageError("the operator aborted the run at the manual stage")
        self.position = heading_deg

    def connect(self) -> None:
        pass

    def travel_window(self) -> TravelWindow | None:
        return None

    def stop(self) -> None:
        pass  # the operator turns the fixture only when asked: nothing moves by itself

    def close(self) -> None:
        pass


def simulation_behind(board: CompassBoard) -> Any:
    """The in-process simulated board behind a mock:// or mock-i2c:// port, or None."""
    from mocks import simulation_behind as behind  # bench starts and turns simulators; mocks never imports bench
    return behind(board.endpoint)


class UnknownStage(ValueError):
    pass


def check_stage_spec(spec: str) -> registry.Scheme:
    """The registered stage ``spec`` names, checked without opening anything (a station checks every fixture's
    stage before it takes a board).

    Raises:
        UnknownStage: no such stage (names the ones there are).
    """
    name = registry.split(spec)[0]
    found = registry.find(Kind.STAGE, name)
    if found is None or (found.origin == "built in" and (":" in found.form) != (":" in spec)):
        listed = [s.form for s in registry.schemes(Kind.STAGE).values() if s.listed]
        raise UnknownStage(f"--stage {spec!r}: expected {', '.join(listed[:-1])} or {listed[-1]}")
    return found


def open_stage(spec: str, board: CompassBoard, *, axis: str = "X", clock: Clock | None = None, settle_s: float = 0.0,
               connect: bool = True, reply_timeout_s: float = 2.0, move_timeout_s: float | None = None,
               tolerance_deg: float | None = None, unlock: bool = False,
               log: Callable[[str], None] | None = None) -> Stage:
    """The stage ``spec`` names (bench.station.registry: mock, manual, grbl:PORT, labgrid, plugins). A GRBL
    stage's port is opened here (a bad port fails at once); with ``connect=False`` the handshake waits for the
    station's "stage" step.

    Raises:
        UnknownStage: no such stage (names the ones there are).
        PortSpecError: a scheme whose optional package is not installed (names the extra).
    """
    found = check_stage_spec(spec)
    rest = registry.split(spec)[1]
    try:
        opener = registry.load(found)
    except registry.MissingExtra as exc:
        raise PortSpecError(str(exc), port=board.port) from None
    stage: Stage = opener(rest, board, axis=axis, clock=clock, settle_s=settle_s, connect=connect,
                          reply_timeout_s=reply_timeout_s, move_timeout_s=move_timeout_s,
                          tolerance_deg=tolerance_deg, unlock=unlock, log=log)
    return stage


def open_mock_stage(rest: str, board: CompassBoard, *, settle_s: float = 0.0, **_: Any) -> Stage:
    """``--stage mock``: turns the in-process simulated board behind the board's port."""
    sim = simulation_behind(board)
    if sim is None:
        raise UnknownStage("--stage mock turns the in-process simulated board: use it with --port mock://... "
                           "or mock-i2c://...; for a separate simulator process use --stage grbl:PORT")
    from mocks.stage import SimulatedStage
    return SimulatedStage(sim, settle_s=settle_s)


def open_manual(rest: str, board: CompassBoard, **_: Any) -> Stage:
    """``--stage manual``: the operator turns the fixture when prompted."""
    return ManualStage()


def open_grbl(rest: str, board: CompassBoard, *, axis: str = "X", clock: Clock | None = None, settle_s: float = 0.0,
              connect: bool = True, reply_timeout_s: float = 2.0, move_timeout_s: float | None = None,
              tolerance_deg: float | None = None, unlock: bool = False,
              log: Callable[[str], None] | None = None) -> Stage:
    """``--stage grbl:PORT``: a GRBL 1.1 controller on PORT (any pyserial port or URL)."""
    if not rest:
        raise UnknownStage("--stage grbl:PORT needs the controller's port, e.g. grbl:/dev/ttyACM0")
    from drivers.grbl import GrblStage
    return GrblStage(rest, axis=axis, clock=clock or board.clock, settle_s=settle_s, connect=connect,
                     reply_timeout_s=reply_timeout_s, move_timeout_s=move_timeout_s, tolerance_deg=tolerance_deg,
                     unlock=unlock, log=log)
