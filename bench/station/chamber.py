"""Climatic chambers, and the chamber run that measures each compensation coil's own tempco.

Through the feedback loop (AN00022 eq. 9) the bridge sensitivity drops out; what is left over
temperature is each coil's own field-factor tempco beyond the note's 0.01 %/K (docs/algorithms.md,
"What the tool cannot remove"). The earth's field is the reference that does not drift: a board
held still while the chamber steps from -40 to +85 degC sees its field through the loop change
only by what each coil's own tempco leaves (:func:`bench.procedures.measure.coil_tempcos_from_probes`).

The run needs only :class:`Chamber`; which chamber is named by a spec string (``--chamber SPEC``):

- ``mock``: the in-process simulated board behind a ``mock://`` or ``mock-i2c://`` port, its
  temperature set directly (it takes it at once: no soak);
- ``mock-control:HOST:PORT``: a simulator process (``compass-bench mock --pty/--tcp``) through its
  control endpoint (the ``control:`` line it prints; PROTOCOL.md §8, ``set temperature_c VALUE``);
- further schemes from plugins (a real chamber's driver: bench.station.registry, docs/plugins.md) or
  :func:`register_scheme`.

Every wait is on the chamber's clock (the board's, injectable), and every request has a deadline.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from bench.procedures.measure import (
    FeedbackTracker,
    ProcedureError,
    coil_tempco_fits,
    feedback_tracker,
    temperature_moved,
)
from bench.station.registry import Kind
from bench.station.schemes import Factory, SchemeRegistry, control_address, control_request, simulation_for_mock
from drivers import Clock, CompassBoard, CompassError, ExitCode, PortSpecError, SystemClock
from firmware_protocol.messages import Axis

# the run's plan: six steps across the KMZ52's range, three readings at averaging 64 at each, at two
# still headings 180 deg apart so that hard iron cannot cancel an axis's field in both; ends at 25 degC
CHAMBER_STEPS_C = (-40.0, -15.0, 10.0, 35.0, 60.0, 85.0)
CHAMBER_HEADINGS_DEG = (45.0, 225.0)
CHAMBER_AVERAGING = 64
CHAMBER_PROBES = 3
CHAMBER_END_C = 25.0
SOAK_S = 600.0  # a climatic chamber and the board in it take minutes to settle at a new temperature
CONTROL_SOAK_S = 0.0  # a simulator process steps its temperature at once
CONTROL_TIMEOUT_S = 5.0
SETTLE_TIMEOUT_S = 3600.0  # a chamber not at its setpoint after an hour is a fault
SETTLE_TOLERANCE_K = 0.5
CHAMBER_RANGE_C = (-60.0, 150.0)  # what a chamber for electronics offers; the KMZ52 is specified -40..+125

Progress = Callable[[int, int, str], None]  # done, total, note


class ChamberError(CompassError):
    """The chamber failed, refused or did not settle: the board's temperature is unknown."""

    exit_code = ExitCode.LINK


class ChamberSpecError(PortSpecError):
    """The chamber spec is not one this tool knows (a user's mistake: exit code 2)."""


class ChamberRunRefused(ProcedureError):
    """A chamber run cannot measure this board (no temperature sensor, no compensation coils)."""

    exit_code = ExitCode.USAGE


@runtime_checkable
class Chamber(Protocol):
    """A climatic chamber: what a real chamber's driver offers. ``name`` says which in messages."""

    name: str

    def set_temperature_c(self, temperature_c: float) -> None:
        """Command the setpoint (returns at once: the chamber then ramps towards it)."""

    def wait_settled(self) -> None:
        """Wait, on the chamber's clock, until the chamber is at its setpoint and has soaked the board."""


def _check_setpoint(temperature_c: float) -> float:
    low, high = CHAMBER_RANGE_C
    if not (math.isfinite(temperature_c) and low <= temperature_c <= high):
        raise ChamberError(f"chamber setpoint {temperature_c!r} degC: must be within {low:g}..{high:g} degC")
    return float(temperature_c)


class SimulationChamber:
    """The in-process simulated board's surroundings (a ``mocks.SimulatedBoard``): its temperature set
    directly, then soaked for ``soak_s`` on the board's clock (simulated: costs nothing)."""

    def __init__(self, simulation: Any, clock: Clock | None = None, soak_s: float = SOAK_S,
                 name: str = "mock") -> None:
        self.simulation = simulation
        self.clock: Clock = clock or simulation.clock
        self.soak_s = soak_s
        self.name = name
        self.setpoint_c: float | None = None

    def set_temperature_c(self, temperature_c: float) -> None:
        self.setpoint_c = _check_setpoint(temperature_c)
        self.simulation.set_runtime("temperature_c", self.setpoint_c)

    def wait_settled(self) -> None:
        self.clock.sleep(self.soak_s)


class ControlChamber:
    """A simulator process's surroundings, through its control endpoint (``set temperature_c``, PROTOCOL.md §8).

    One TCP connection per request, each with a deadline. ``wait_settled`` polls the endpoint's
    temperature until it is at the setpoint, then soaks ``soak_s`` on the clock.
    """

    def __init__(self, host: str, port: int, *, clock: Clock | None = None, soak_s: float = CONTROL_SOAK_S,
                 timeout_s: float = CONTROL_TIMEOUT_S, settle_timeout_s: float = SETTLE_TIMEOUT_S) -> None:
        self.host, self.port = host, port
        self.clock: Clock = clock or SystemClock()
        self.soak_s = soak_s
        self.timeout_s = timeout_s
        self.settle_timeout_s = settle_timeout_s
        self.name = f"mock-control:{host}:{port}"
        self.setpoint_c: float | None = None

    def request(self, line: str) -> str:
        """Send one control line; the value after ``ok``. Raises ChamberError on any failure."""
        return control_request(self.host, self.port, line, self.timeout_s, "chamber", ChamberError)

    def temperature_c(self) -> float:
        value = self.request("get temperature_c")
        try:
            return float(json.loads(value))
        except (ValueError, TypeError):
            raise ChamberError(f"chamber {self.host}:{self.port}: unexpected temperature {value!r} (not a "
                               f"simulator's control endpoint?)") from None

    def set_temperature_c(self, temperature_c: float) -> None:
        self.setpoint_c = _check_setpoint(temperature_c)
        self.request(f"set temperature_c {self.setpoint_c!r}")

    def wait_settled(self) -> None:
        if self.setpoint_c is None:
            raise ChamberError(f"chamber {self.name}: no setpoint to settle at")
        deadline = self.clock.monotonic() + self.settle_timeout_s
        while abs(self.temperature_c() - self.setpoint_c) > SETTLE_TOLERANCE_K:
            if self.clock.monotonic() > deadline:
                raise ChamberError(f"chamber {self.name}: not at {self.setpoint_c:g} degC within "
                                   f"{self.settle_timeout_s:g} s")
            self.clock.sleep(1.0)
        self.clock.sleep(self.soak_s)


SchemeFactory = Factory[Chamber]
_REGISTRY: SchemeRegistry[Chamber] = SchemeRegistry(Kind.CHAMBER, "--chamber", "chamber", ChamberSpecError)


def register_scheme(scheme: str, factory: SchemeFactory) -> None:
    """Let :func:`open_chamber` open ``SCHEME:REST`` (or the bare ``SCHEME``) with ``factory``."""
    _REGISTRY.register(scheme, factory)


def open_mock_chamber(rest: str, board: CompassBoard | None, clock: Clock | None) -> Chamber:
    sim = simulation_for_mock("--chamber", rest, board, "sets the in-process simulated board's temperature",
                              ChamberSpecError)
    # the simulated board takes its new temperature at once: the host is told (temperature_moved) instead of
    # waiting out a real chamber's minutes on the real clock a command line runs on
    return SimulationChamber(sim, clock, soak_s=0.0)


def open_control_chamber(rest: str, board: CompassBoard | None, clock: Clock | None) -> Chamber:
    host, port = control_address("--chamber", rest, ChamberSpecError)
    return ControlChamber(host, port, clock=clock)




def check_spec(spec: str) -> None:
    """Raise ChamberSpecError unless ``spec`` names a known kind of chamber (nothing is opened)."""
    _REGISTRY.scheme(spec)


def open_chamber(spec: str, board: CompassBoard | None = None, clock: Clock | None = None) -> Chamber:
    """The chamber ``spec`` names, with the board in it.

    Raises:
        ChamberSpecError: an unknown scheme or a malformed spec (names what would be right).
    """
    return _REGISTRY.open(spec, board, clock)


# --- the chamber run ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CoilTempco:
    """One coil's result: its own field-factor tempco, or None and why not."""

    axis: Axis
    tempco_pct_per_k: float | None
    reason: str = ""  # why not measured ("" when measured)
    field_a_per_m: float = 0.0  # the field along the axis at the attitude it was measured at (25 degC)
    heading_deg: float | None = None  # that attitude (the stage's heading; None without a stage)

    def as_dict(self) -> dict[str, Any]:
        return {"axis": self.axis.name.lower(), "coil_tempco_pct_per_k": self.tempco_pct_per_k,
                "reason": self.reason, "field_a_per_m": self.field_a_per_m, "heading_deg": self.heading_deg}


@dataclass(frozen=True)
class ChamberRun:
    """A chamber run's result: per axis of the board, its coil's tempco or the reason there is none."""

    coils: tuple[CoilTempco, ...]
    steps_c: tuple[float, ...]  # the chamber's setpoints
    headings_deg: tuple[float | None, ...]  # the still attitudes
    board_temperature_c: tuple[float, ...]  # the board's own sensor, at every reading kept
    readings: int
    readings_flagged: int  # clipped, upset or unconverged: kept out
    chamber: str
    seconds: float  # on the board's clock

    @property
    def temperature_span_k(self) -> float:
        return float(np.ptp(self.board_temperature_c)) if self.board_temperature_c else 0.0

    def measured(self) -> dict[Axis, float]:
        """The coils it measured, {axis: %/K} (what ``FeedbackTracker.coil_tempco_pct_per_k`` takes)."""
        return {c.axis: c.tempco_pct_per_k for c in self.coils if c.tempco_pct_per_k is not None}

    def as_dict(self) -> dict[str, Any]:
        return {"coils": [c.as_dict() for c in self.coils],
                "coil_tempco_pct_per_k": [c.tempco_pct_per_k for c in self.coils],
                "axes": [c.axis.name.lower() for c in self.coils], "steps_c": list(self.steps_c),
                "headings_deg": list(self.headings_deg), "temperature_span_k": self.temperature_span_k,
                "board_temperature_min_c": min(self.board_temperature_c, default=None),
                "board_temperature_max_c": max(self.board_temperature_c, default=None),
                "readings": self.readings, "readings_flagged": self.readings_flagged, "chamber": self.chamber,
                "seconds": self.seconds}


def check_board_for_chamber_run(board: CompassBoard) -> tuple[Axis, ...]:
    """The axes a chamber run can measure (those with a compensation coil); refused with the true cause."""
    info = board.info
    if not info.temperature:
        raise ChamberRunRefused("a chamber run reads the board's own temperature sensor, and this board reports "
                                "none: its coils' tempcos cannot be measured (the loop uses the note's 0.01 %/K)",
                                port=board.port)
    axes = tuple(a for i, a in enumerate(info.axes) if info.coil_field_factor_a_per_m_per_ma[i] > 0)
    if not axes:
        raise ChamberRunRefused("a chamber run measures each compensation coil through the feedback loop, and "
                                "this board reports no compensation coils (it measures open loop)", port=board.port)
    return axes


def _probe_at(tracker: FeedbackTracker, axes: tuple[Axis, ...], averaging: int, probes: int,
              temps: list[float], fields: list[tuple[float, ...]]) -> int:
    """``probes`` readings through the loop; the trusted ones appended. Returns how many were flagged."""
    flagged = 0
    for _ in range(probes):
        r = tracker.measure(axes, averaging=averaging)
        if r.flagged or not r.converged or r.temperature_c is None:
            flagged += 1
            continue
        temps.append(r.temperature_c)
        fields.append(r.field_a_per_m)
    return flagged


def _attitudes(stage: Any, headings_deg: Sequence[float]) -> tuple[float | None, ...]:
    return tuple(float(h) for h in headings_deg) if stage is not None else (None,)


def _leave_after_failure(tracker: FeedbackTracker, chamber: Chamber, end_c: float) -> None:
    """An interrupted run still leaves the chamber set to ``end_c`` (not at -40 degC) and the coils released;
    a second failure here (board or chamber gone) must not hide the first, so it is dropped."""
    undos: tuple[Callable[[], None], ...] = (tracker.release, lambda: chamber.set_temperature_c(end_c))
    for undo in undos:
        try:
            undo()
        except Exception:  # noqa: BLE001, S110 - the original error is the one to report
            pass


def chamber_run(board: CompassBoard, chamber: Chamber, stage: Any = None, *,
                steps_c: Sequence[float] = CHAMBER_STEPS_C, headings_deg: Sequence[float] = CHAMBER_HEADINGS_DEG,
                averaging: int = CHAMBER_AVERAGING, probes: int = CHAMBER_PROBES, end_c: float = CHAMBER_END_C,
                progress: Progress | None = None) -> ChamberRun:
    """Each coil's own field-factor tempco from a chamber run (docs/algorithms.md, "What the tool cannot remove").

    The board held still (with ``stage``, at each of ``headings_deg`` in turn; without, as it stands)
    while the chamber steps through ``steps_c``; at each step ``probes`` readings through the feedback
    loop, each against the board's own temperature sensor (not the setpoint). Per axis the attitude
    where it sees the most field gives its tempco. The chamber is left at ``end_c``, the coils released.
    The tracker's own tempcos are left as they were (``FeedbackTracker.coil_tempco_pct_per_k``): the
    caller decides whether to use ``measured()``.
    """
    axes = check_board_for_chamber_run(board)
    averaging = board.clamp_averaging(averaging)
    tracker = feedback_tracker(board)
    attitudes = _attitudes(stage, headings_deg)
    total, done, flagged = len(attitudes) * len(steps_c), 0, 0
    started = board.clock.monotonic()
    best: dict[Axis, CoilTempco] = {}
    all_temps: list[float] = []
    try:
        for psi in attitudes:
            if psi is not None:
                stage.move_to(psi)
            temps: list[float] = []
            fields: list[tuple[float, ...]] = []
            for t in steps_c:
                if progress is not None:
                    progress(done, total, f"{t:g} degC" + (f" at {psi:g} deg" if psi is not None else ""))
                chamber.set_temperature_c(t)
                chamber.wait_settled()
                temperature_moved(board)
                flagged += _probe_at(tracker, axes, averaging, probes, temps, fields)
                done += 1
            all_temps += temps
            for i, (tempco, reason, strength) in enumerate(coil_tempco_fits(temps, fields, n_axes=len(axes))):
                a = axes[i]
                kept = best.get(a)
                if kept is None or (kept.tempco_pct_per_k is None and tempco is not None) or (
                        tempco is not None and strength > kept.field_a_per_m):
                    best[a] = CoilTempco(a, tempco, reason, strength, psi)
    except BaseException:  # Ctrl-C or a failure mid-run: the chamber back to end_c, the coils released
        _leave_after_failure(tracker, chamber, end_c)
        raise
    tracker.release()
    chamber.set_temperature_c(end_c)
    chamber.wait_settled()
    temperature_moved(board)
    if progress is not None:
        progress(total, total, f"{end_c:g} degC")
    coils = tuple(best.get(a, CoilTempco(a, None, "no compensation coil")) for a in board.info.axes)
    return ChamberRun(coils, tuple(float(t) for t in steps_c), attitudes, tuple(all_temps),
                      total * probes, flagged, chamber.name, board.clock.monotonic() - started)
