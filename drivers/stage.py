"""What a stage is to the station: the contract every turntable, fixture or simulated hand keeps.

A stage turns the board to a heading (and, where it can, a pitch and roll). What one stage can do
and another cannot is declared by the stage itself, never probed:

- ``supports_tilt``: it sets pitch and roll as well as the heading (a simulated hand does; a
  turntable does not).
- ``reports_position_in_motion``: it says where it is while it turns (:class:`TurningStage`:
  ``begin_move``/``poll``/``finish_move``), so a capture can stream through one continuous turn.
- ``has_work_offset``: the positions it reports are machine positions recovered through a work
  offset (GRBL's WCO with ``$10`` reporting work positions); its moves are in machine
  coordinates, so no work offset can shift them.

``stop()`` is part of every stage: a stage that moves by itself stops moving (a GRBL feed hold,
then a reset); a stage that only moves when asked (the operator, the simulator) has nothing to
stop and does nothing. Implementations keep this contract structurally (drivers.grbl.GrblStage,
mocks.stage.SimulatedStage, bench.station.stages.ManualStage); mypy checks them where they are
used as a :class:`Stage`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, cast

from .clock import Clock


@dataclass(frozen=True)
class TravelWindow:
    """The machine positions a stage's moves may reach, and what limits them, in the stage's own words.

    ``limited_by`` ("soft limits on ($20=1)"), ``set_by`` (" ($130=200)": the setting that sets the
    span, with its leading space) and ``widen`` (what the operator changes for more travel) go into the
    station's message when the window is narrower than a capture turn.
    """

    low_deg: float
    high_deg: float
    limited_by: str = "limits on its travel"
    set_by: str = ""
    widen: str = "give the stage more travel"

    @property
    def span_deg(self) -> float:
        """The travel between the window's ends."""
        return self.high_deg - self.low_deg


@dataclass(frozen=True)
class PositionReport:
    """Where the table was, and when (the host's clock).

    A status report's position with the time it was taken. A controller reads its position when
    it sees the request and sends the report after it, so the reading lies between the request
    leaving and the report starting to arrive; ``time_s`` is the middle of that window and
    ``time_sigma_s`` its spread (a uniform window: width / sqrt 12).
    """

    time_s: float
    time_sigma_s: float
    position_deg: float | None
    state: str  # the controller's own word for it (GRBL: Idle, Run, Hold, ...), for messages
    idle: bool = False  # it stands still and takes the next move
    moving: bool = False  # it is turning a move as planned (not held, homing or jogging)


@dataclass(frozen=True)
class Move:
    """A move sent to the stage and not yet waited for."""

    target_deg: float
    start_deg: float
    gcode: str
    ok_time_s: float
    sent_time_s: float  # the table stood still at start_deg until at least then


class Stage(Protocol):
    """Something that turns the board: a turntable, a person, or the simulator."""

    @property
    def supports_tilt(self) -> bool:
        """It sets pitch and roll, not only the heading."""

    @property
    def reports_position_in_motion(self) -> bool:
        """It is a :class:`TurningStage`: it reports its position while it turns."""

    @property
    def has_work_offset(self) -> bool:
        """Its reported positions are machine positions recovered through a work offset."""

    @property
    def connected(self) -> bool:
        """It is ready to move (a stage with no handshake always is)."""

    @property
    def position_deg(self) -> float | None:
        """Where it reports it stands (machine degrees), or None when it does not report its position."""

    @property
    def moving(self) -> bool:
        """A move was sent and has not been seen to end: :meth:`stop` halts it.

        Always False for a stage whose moves are done when ``move_to`` returns.
        """

    def connect(self) -> None:
        """Make it ready to move (a GRBL handshake); nothing for a stage that needs none."""

    def move_to(self, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> None:
        """Turn to ``heading_deg`` (and tilt, where ``supports_tilt``) and return once it stands there."""

    def travel_window(self) -> TravelWindow | None:
        """The positions its moves may reach, or None when it turns without limit."""

    def stop(self) -> None:
        """Stop moving now; nothing for a stage that only moves when asked."""

    def close(self) -> None:
        """Release the stage (its port); it keeps its state."""


class MotionSettings(Protocol):
    """How a turning stage moves: its planner's rate and acceleration, and its reports' resolution."""

    @property
    def speed_deg_per_s(self) -> float:
        """The rate of a rapid move."""

    @property
    def accel_deg_per_s2(self) -> float:
        """The acceleration of a rapid move."""

    @property
    def report_resolution_deg(self) -> float:
        """The last digit of a position report."""

    def move_time_s(self, distance_deg: float) -> float:
        """The planner's time for a move of ``distance_deg`` from rest to rest."""


class TurningStage(Stage, Protocol):
    """A stage that reports where it is while it moves (``reports_position_in_motion``: drivers.grbl.GrblStage)."""

    @property
    def clock(self) -> Clock:
        """The clock its reports' times are on."""

    @property
    def status_requests(self) -> int:
        """Position requests sent so far."""

    @property
    def settle_s(self) -> float:
        """How long it waits after a move before the board is read."""

    @property
    def tolerance_deg(self) -> float:
        """How near a target a move ends."""

    @property
    def settings(self) -> MotionSettings | None:
        """Its motion settings once connected (None before)."""

    def begin_move(self, heading_deg: float) -> Move:
        """Send the move and return while it turns."""

    def finish_move(self, move: Move) -> None:
        """Wait until it stands at the move's target."""

    def poll(self) -> PositionReport:
        """One position request: where it is and when that was."""

    def next_poll_s(self) -> float:
        """When the next position request is due (its clock)."""


def as_turning(stage: Stage) -> TurningStage | None:
    """``stage`` as a :class:`TurningStage` when it declares ``reports_position_in_motion``, else None."""
    return cast(TurningStage, stage) if stage.reports_position_in_motion else None
