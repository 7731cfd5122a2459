"""Measurement procedures: a board (through drivers/) and the pure algorithms, orchestrated.

Nothing here knows of the simulator: these run the same on a real board.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from bench.algorithms import kmz52
from bench.algorithms.conditioning import bridge_to_field_a_per_m, flip_signal, refresh_signal
from bench.algorithms.direction import Segment, heading_deg, segment, segment_of_heading
from bench.algorithms.tilt import pitch_roll_deg, tilt_compensated_heading_deg
from drivers import CompassBoard, CompassError, ExitCode
from drivers.board import BoardInfo, FlippedReading
from firmware_protocol.calibration import COIL_TEMPCO_LIMIT_PCT_PER_K
from firmware_protocol.messages import Axis, Polarity


class ProcedureError(CompassError):
    """A measurement could not give a trustworthy number (saturation, no convergence)."""


class FeedbackSaturated(ProcedureError):
    """The field along an axis is beyond what the compensation coil can cancel."""


def codes_per_a_per_m_nominal(info: BoardInfo) -> float:
    """ADC codes per A/m of sensed field for the KMZ52's nominal sensitivity and the board's figures."""
    bridge_mv_per_v = kmz52.SENSITIVITY_MV_PER_V_PER_KA_PER_M / 1000.0  # per A/m
    volts = bridge_mv_per_v / 1000.0 * info.sensor_supply_v * info.preamp_gain
    return volts / info.adc_lsb_v


def codes_to_field_a_per_m(info: BoardInfo, codes: Sequence[float] | np.ndarray) -> np.ndarray:
    """Open-loop field (note eq. 10 inverted) from offset-free signals in ADC codes."""
    mv_per_v = np.array([info.code_to_bridge_mv_per_v(float(c)) for c in np.atleast_1d(codes)])
    return bridge_to_field_a_per_m(mv_per_v)


class MeasurementMode(enum.Enum):
    """How a field is measured: nulled by the compensation coils (eq. 9), or read off the bridge (eq. 10)."""

    FEEDBACK = "feedback"
    OPEN_LOOP = "open_loop"


def has_compensation_coils(info: BoardInfo, axes: Iterable[Axis] | None = None) -> bool:
    """Every one of these axes (default: all fitted) has a compensation coil the board reports."""
    axes = tuple(axes) if axes is not None else info.axes
    return all(info.coil_field_factor_a_per_m_per_ma[info.axes.index(a)] > 0 for a in axes)


def resolve_mode(info: BoardInfo, mode: MeasurementMode | None = None, *, open_loop: bool = False,
                 axes: Iterable[Axis] | None = None) -> MeasurementMode:
    """The mode to use: as asked, else feedback wherever the board has compensation coils (the default)."""
    if open_loop:
        return MeasurementMode.OPEN_LOOP
    if mode is not None:
        return mode
    return MeasurementMode.FEEDBACK if has_compensation_coils(info, axes) else MeasurementMode.OPEN_LOOP


@dataclass(frozen=True)
class FieldReading:
    axes: tuple[Axis, ...]
    field_a_per_m: tuple[float, ...]
    signal_code: tuple[float, ...]
    offset_code: tuple[float, ...] | None  # None when not flipped
    flip: bool
    clipped: tuple[Axis, ...] = ()
    upset: tuple[Axis, ...] = ()  # the offset jumped: a sensor flipped unprompted during the pair
    mode: MeasurementMode = MeasurementMode.OPEN_LOOP
    current_ma: tuple[float, ...] | None = None  # feedback: the coil currents that null the field
    temperature_c: float | None = None  # feedback: the board temperature the coil factor was taken at
    iterations: int = 0  # feedback: loop iterations (bridge readings) this reading took
    converged: bool = True

    @property
    def flagged(self) -> bool:
        """Not to be trusted (saturated or upset): kept out of calibrations."""
        return bool(self.clipped or self.upset)


UPSET_MIN_A_PER_M = 0.08  # an offset jump this large (or more) is an upset: 0.25 deg of heading in 19 A/m
UPSET_MIN_CODES = 3.0  # and at least a few ADC codes, above quantisation
UPSET_SIGNAL_FRACTION = 0.01  # flip asymmetry moves the flipped mean by a little of the signal
UPSET_REMEASURES = 2  # a suspect pair is flipped and measured again this many times before it is flagged
# a trusted offset older than this is taken afresh (two agreeing pairs): Vo drifts up to 3 µV/V per kelvin,
# 0.2 A/m, so after an idle spell in which the temperature moved it would flag every reading as an upset
UPSET_REFERENCE_MAX_AGE_S = 5.0


def _offset_jumped(offset: float, signal: float, ref_offset: float, ref_signal: float, min_codes: float) -> bool:
    """Vo drifts slowly (µV/V per kelvin); a sensor that flipped unprompted between the SET and the
    RESET sample reads the same polarity twice, and Vo jumps by about the signal."""
    threshold = max(min_codes, UPSET_SIGNAL_FRACTION * max(abs(ref_signal), abs(signal)))
    return abs(offset - ref_offset) > threshold


def _min_jump_codes(board: CompassBoard) -> float:
    return max(UPSET_MIN_CODES, UPSET_MIN_A_PER_M * codes_per_a_per_m_nominal(board.info))


def _suspect_axes(board: CompassBoard, axes: tuple[Axis, ...], signal: np.ndarray, offset: np.ndarray
                  ) -> tuple[Axis, ...]:
    """Axes whose flip offset disagrees with the trusted one of this board (none yet: none)."""
    last = session_of(board).offsets
    return tuple(a for i, a in enumerate(axes) if a in last and
                 _offset_jumped(float(offset[i]), float(signal[i]), *last[a][:2], _min_jump_codes(board)))


def _flipped_pair(board: CompassBoard, axes: Iterable[Axis] | None, averaging: int
                  ) -> tuple[Any, np.ndarray, np.ndarray]:
    r = board.read_flipped(axes, averaging=averaging)
    signal, offset = flip_signal(r.set_code, r.reset_code)
    return r, np.asarray(signal, dtype=float), np.asarray(offset, dtype=float)


def _trusted_pair(board: CompassBoard, axes: Iterable[Axis] | None, averaging: int
                  ) -> tuple[Any, np.ndarray, np.ndarray, tuple[Axis, ...]]:
    """A flip pair checked against the sensor's physics, from the first reading on.

    With a trusted offset for the board, a pair whose offset jumped is flipped and measured again
    (up to UPSET_REMEASURES times) and flagged only if it stays suspect. Without one (the first
    reading of a process, or the last trusted one older than UPSET_REFERENCE_MAX_AGE_S, in which the
    temperature may have moved the offset further than an upset would), a second pair is taken: two
    pairs that agree become the reference; two that disagree are settled by a third (the two that
    agree win; no two agreeing: flagged).
    """
    last = session_of(board).offsets
    r, signal, offset = _flipped_pair(board, axes, averaging)
    now = board.clock.monotonic()
    fresh = [a for a in r.axes if a not in last or now - last[a][2] > UPSET_REFERENCE_MAX_AGE_S]
    if fresh:
        pairs = [(r, signal, offset)]
        pairs.append(_flipped_pair(board, axes, averaging))
        agree = _agreeing(r.axes, fresh, pairs, _min_jump_codes(board))
        if agree is None:
            pairs.append(_flipped_pair(board, axes, averaging))
            agree = _agreeing(r.axes, fresh, pairs, _min_jump_codes(board))
        if agree is not None:
            r, signal, offset = pairs[agree]
            for i, a in enumerate(r.axes):
                if a in fresh:
                    last[a] = (float(offset[i]), float(signal[i]), board.clock.monotonic())
        else:
            return r, signal, offset, tuple(fresh)
    for _ in range(UPSET_REMEASURES):
        suspect = _suspect_axes(board, r.axes, signal, offset)
        if not suspect:
            break
        r, signal, offset = _flipped_pair(board, axes, averaging)  # flip again and measure again
    suspect = _suspect_axes(board, r.axes, signal, offset)
    for i, a in enumerate(r.axes):
        if a not in suspect:
            last[a] = (float(offset[i]), float(signal[i]), board.clock.monotonic())  # it follows the slow drift
    return r, signal, offset, suspect


def _agreeing(axes: tuple[Axis, ...], fresh: list[Axis], pairs: list[tuple[Any, np.ndarray, np.ndarray]],
              min_codes: float) -> int | None:
    """Index of the latest pair that agrees with another on every fresh axis, or None."""
    idx = [axes.index(a) for a in fresh]
    for j in range(len(pairs) - 1, -1, -1):
        for k in range(len(pairs)):
            if k != j and not any(_offset_jumped(float(pairs[j][2][i]), float(pairs[j][1][i]), float(pairs[k][2][i]),
                                                 float(pairs[k][1][i]), min_codes) for i in idx):
                return j
    return None


def read_field(board: CompassBoard, averaging: int = 16, flip: bool = True,
               axes: Iterable[Axis] | None = None) -> FieldReading:
    """Open-loop field per axis: offset cancelled by flipping (eq. 4, 5), or one polarity.

    Coil currents a feedback loop left on in this process are switched off first, so an
    open-loop reading never carries a coil field (:func:`release_compensation` for a board
    another process may have left energised).

    A flipped reading is checked for upsets (a sensor that flipped unprompted) from the first
    reading on; an axis that stays suspect after re-measuring is in ``upset``.
    """
    info = board.info
    tracker = session_of(board).feedback
    if tracker is not None:
        tracker.release()
    if flip:
        r, signal, offset, upset = _trusted_pair(board, axes, averaging)
        return FieldReading(r.axes, _floats(codes_to_field_a_per_m(info, signal)), _floats(signal),
                            _floats(offset), True, r.clipped, upset)
    board.flip(Polarity.SET)
    raw = board.read_raw(axes, averaging=averaging)
    signal = np.array(raw.level_code)
    return FieldReading(raw.axes, _floats(codes_to_field_a_per_m(info, signal)), _floats(signal), None, False,
                        raw.clipped)


def _floats(values: Iterable[float]) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


class OffsetRefresher:
    """Offset refresh mode (eq. 6): flip only every ``every_n`` samples or ``every_s`` seconds.

    Between refreshes one polarity (SET) is read and the stored offset Vo subtracted.
    """

    def __init__(self, board: CompassBoard, every_n: int | None = None, every_s: float | None = None,
                 averaging: int = 16, axes: Iterable[Axis] | None = None) -> None:
        if every_n is None and every_s is None:
            raise ValueError("give every_n, every_s or both")
        if every_n is not None and every_n < 1:
            raise ValueError("every_n must be 1 or more")
        self.board = board
        self.every_n = every_n
        self.every_s = every_s
        self.averaging = averaging
        self.axes = tuple(axes) if axes is not None else board.info.axes
        self._offset: np.ndarray | None = None
        self._since = 0
        self._refreshed_at = 0.0
        self.refreshes = 0

    def _due(self) -> bool:
        if self._offset is None:
            return True
        if self.every_n is not None and self._since >= self.every_n:
            return True
        return self.every_s is not None and self.board.clock.monotonic() - self._refreshed_at >= self.every_s

    def read(self) -> tuple[np.ndarray, bool]:
        """(signal per axis in ADC codes, whether this sample refreshed the offset)."""
        if self._due():
            r = self.board.read_flipped(self.axes, averaging=self.averaging)
            signal, self._offset = flip_signal(r.set_code, r.reset_code)
            self.board.flip(Polarity.SET)
            self._since = 1
            self._refreshed_at = self.board.clock.monotonic()
            self.refreshes += 1
            return signal, True
        raw = self.board.read_raw(self.axes, averaging=self.averaging)
        self._since += 1
        assert self._offset is not None
        return refresh_signal(raw.level_code, self._offset), False


@dataclass(frozen=True)
class FeedbackResult:
    axes: tuple[Axis, ...]
    field_a_per_m: tuple[float, ...]
    current_ma: tuple[float, ...]
    dac_code: tuple[int, ...]
    residual_a_per_m: tuple[float, ...]
    iterations: int
    converged: bool


def measure_feedback(board: CompassBoard, axes: Iterable[Axis] | None = None, averaging: int = 16,
                     max_iterations: int = 40, tolerance_a_per_m: float = 0.02,
                     leave_compensation: bool = False) -> FeedbackResult:
    """Closed-loop field measurement: null each flipped bridge signal with its coil current.

    The board's :class:`FeedbackTracker` does the work; the coils are released afterwards unless
    ``leave_compensation``. The result does not depend on the bridge sensitivity (eq. 9), only on
    the coil's field factor. A field beyond the coil's range raises FeedbackSaturated naming the
    axis and the current it needed.
    """
    tracker = feedback_tracker(board)
    try:
        r = tracker.measure(axes, averaging=averaging, max_iterations=max_iterations,
                            tolerance_a_per_m=tolerance_a_per_m, raise_saturated=True)
    finally:
        if not leave_compensation:
            tracker.release(force=True)
    assert r.current_ma is not None
    info = board.info
    return FeedbackResult(r.axes, r.field_a_per_m, r.current_ma, tuple(info.ma_to_dac_code(c) for c in r.current_ma),
                          tuple(s / codes_per_a_per_m_nominal(info) for s in r.signal_code), r.iterations,
                          r.converged)


COIL_REFERENCE_TEMPERATURE_C = 25.0  # the board reports its coils' field factor at this temperature
TEMPERATURE_EVERY_S = 1.0  # the feedback loop re-reads the board temperature this often
FEEDBACK_TOLERANCE_A_PER_M = 0.02  # residual left in the loop at averaging 16 (x sqrt(16/averaging) otherwise)
FEEDBACK_MAX_ITERATIONS = 12
GAIN_STEP_MIN_A_PER_M = 0.5  # a current step at least this large (in field) measures the loop gain


def coil_factor_at_a_per_m_per_ma(factor_25_a_per_m_per_ma: float, temperature_c: float,
                                  tempco_pct_per_k: float = kmz52.COIL_TEMPCO_PCT_PER_K) -> float:
    """The coil's field factor at a temperature: the note's 0.01 %/K (§5.5.7), or the coil's own
    tempco where it was measured (:func:`coil_tempcos_from_probes`)."""
    dt = temperature_c - COIL_REFERENCE_TEMPERATURE_C
    return factor_25_a_per_m_per_ma * (1.0 + tempco_pct_per_k / 100.0 * dt)


COIL_TEMPCO_MIN_FIELD_A_PER_M = 5.0  # an axis needs this much field for its closed-loop scale drift to show
COIL_TEMPCO_MIN_SPAN_K = 20.0  # and the temperature must move this much: 0.001 %/K over 20 K is 0.02 %


def coil_tempco_fits(temperature_c: ArrayLike, field_a_per_m: ArrayLike,
                     assumed_pct_per_k: Sequence[float] | float = kmz52.COIL_TEMPCO_PCT_PER_K,
                     min_field_a_per_m: float = COIL_TEMPCO_MIN_FIELD_A_PER_M,
                     min_span_k: float = COIL_TEMPCO_MIN_SPAN_K, n_axes: int | None = None
                     ) -> tuple[tuple[float | None, str, float], ...]:
    """Per axis (tempco %/K or None, why not, |mean field| A/m) from a still board's field, measured
    through the feedback loop while the temperature moves: :func:`coil_tempcos_from_probes` with
    the reason for each None. ``n_axes`` gives the count when there are no readings at all."""
    t = np.asarray(temperature_c, dtype=float)
    f = np.asarray(field_a_per_m, dtype=float)
    f = np.zeros((0, n_axes or 0)) if f.size == 0 else np.atleast_2d(f)
    n = f.shape[1]
    assumed = np.broadcast_to(np.asarray(assumed_pct_per_k, dtype=float), (n,))
    strength = np.abs(np.mean(f, axis=0)) if len(f) else np.zeros(n)
    span = float(np.ptp(t)) if len(t) else 0.0
    if len(t) < 3 or not np.all(np.isfinite(t)):
        return tuple((None, f"{len(t)} trusted readings with the board's temperature: a slope needs 3 or more",
                      float(strength[i])) for i in range(n))
    if span < min_span_k:
        return tuple((None, f"the board's temperature moved {span:.1f} K: the span is too small to tell "
                      f"0.001 %/K apart (needs {min_span_k:g} K)", float(strength[i])) for i in range(n))
    out: list[tuple[float | None, str, float]] = []
    for i in range(n):
        slope, intercept = np.polyfit(t, f[:, i], 1)
        at_ref = intercept + slope * COIL_REFERENCE_TEMPERATURE_C
        if abs(at_ref) < min_field_a_per_m:
            out.append((None, f"too little field along the axis ({abs(at_ref):.1f} A/m; needs "
                        f"{min_field_a_per_m:g} A/m for its scale drift to show)", float(strength[i])))
            continue
        out.append((float(assumed[i] - slope / at_ref * 100.0), "", float(strength[i])))
    return tuple(out)


def coil_tempcos_from_probes(temperature_c: ArrayLike, field_a_per_m: ArrayLike,
                             assumed_pct_per_k: Sequence[float] | float = kmz52.COIL_TEMPCO_PCT_PER_K,
                             min_field_a_per_m: float = COIL_TEMPCO_MIN_FIELD_A_PER_M,
                             min_span_k: float = COIL_TEMPCO_MIN_SPAN_K) -> tuple[float | None, ...]:
    """Each coil's own field-factor tempco (%/K) from a still board's field, measured through the
    feedback loop while the temperature moves (the earth's field is the reference: it does not
    drift). The loop reads H k_assumed(T) / k_true(T), so its relative slope is the assumed tempco
    minus the coil's own. None for an axis with too little field, or all None when the temperature
    moved too little to tell 0.001 %/K apart (:func:`coil_tempco_fits` says why).
    """
    return tuple(c for c, _, _ in coil_tempco_fits(temperature_c, field_a_per_m, assumed_pct_per_k,
                                                   min_field_a_per_m, min_span_k))


@dataclass
class _Iteration:
    """One bridge reading of the loop, at the currents it was taken at."""

    reading: FlippedReading
    signal: np.ndarray
    offset: np.ndarray
    residual: np.ndarray  # nominal A/m
    current_ma: np.ndarray
    upset: tuple[Axis, ...] = ()  # axes still suspect after re-measuring (see _trusted_pair)


class FeedbackTracker:
    """Electro-magnetic feedback that tracks (AN00022 §5.3, eq. 9): one per board.

    Each reading starts from the currents the last one left, so a field that moved a
    little costs one or two bridge readings, not a settling from zero. Per axis: read the
    flipped residual r (nominal A/m), the field is H = -k(T) I + r / g, where g is the
    loop gain (bridge scale over nominal) the tracker measures from its own current
    steps; done when |r| is within the tolerance, else I -= r / (g k) and read again. The
    result depends on the coil's field factor k(T) (0.01 %/K, corrected with the board's
    temperature sensor), not on the bridge sensitivity (-0.31 %/K): r is nulled.

    The currents are the board's (``CompassBoard.compensation_code``), so code that sets a
    coil itself never leaves the tracker with a wrong idea of them.
    """

    def __init__(self, board: CompassBoard, tolerance_a_per_m: float = FEEDBACK_TOLERANCE_A_PER_M,
                 max_iterations: int = FEEDBACK_MAX_ITERATIONS, temperature_every_s: float = TEMPERATURE_EVERY_S
                 ) -> None:
        self.board = board
        self.tolerance_a_per_m = tolerance_a_per_m
        self.max_iterations = max_iterations
        self.temperature_every_s = temperature_every_s
        self.gain: dict[Axis, float] = {}  # the loop gain per axis, at the temperature of the last reading
        self._gain_temperature_c: dict[Axis, float] = {}  # where it was (re)based
        # each coil's own field-factor tempco where it was measured (coil_tempcos_from_probes); else 0.01 %/K
        self.coil_tempco_pct_per_k: dict[Axis, float] = {}
        self.coil_tempcos: CoilTempcos | None = None  # what use_coil_tempcos set them from, with the source
        self.temperature_c: float | None = None
        self._temperature_at = -math.inf
        self._left_on: dict[Axis, int] = {}  # what this tracker set last, per axis
        self.readings = 0  # bridge readings taken, for the rate figures
        self.measurements = 0
        self._held: dict[Axis, int] = {}
        try:  # a board another process left energised: start from what it holds
            state = board.get_state()
            self._held = {a: int(state.dac_codes[int(a)]) for a in board.info.axes}
        except CompassError:
            pass

    # --- currents ---------------------------------------------------------------------------
    def code(self, axis: Axis) -> int:
        """The DAC code on the axis's coil now."""
        code = self.board.compensation_code(axis)
        return self._held.get(axis, 0) if code is None else code

    def _set(self, axis: Axis, code: int) -> None:
        if code != self.code(axis):
            self.board.set_compensation(axis, code)
        self._left_on[axis] = code

    def release(self, force: bool = False) -> None:
        """Switch off the currents this tracker left on (``force``: every coil current)."""
        for axis in self.board.info.axes:
            code = self.code(axis)
            if code and (force or self._left_on.get(axis) == code):
                self.board.set_compensation(axis, 0)
            self._left_on.pop(axis, None)

    def forget_temperature(self) -> None:
        """The board's temperature is known to have moved (a chamber step): the next reading re-reads it."""
        self._temperature_at = -math.inf

    def _temperature(self) -> float | None:
        """The board temperature for the coil correction (re-read once a second); None without a sensor."""
        if not self.board.info.temperature:
            return None  # no sensor: the coil factor as reported (25 degC), its 0.01 %/K uncorrected
        now = self.board.clock.monotonic()
        if not self.board.info.temperature:
            return 25.0  # no sensor (PROTOCOL.md §4.2): the coil factor stays at its IDENTIFY figure (25 degC)
        if self.temperature_c is None or now - self._temperature_at >= self.temperature_every_s:
            self.temperature_c = self.board.read_temperature_c()
            self._temperature_at = now
        return self.temperature_c

    # --- the loop ---------------------------------------------------------------------------
    def _read(self, axes: tuple[Axis, ...], averaging: int) -> _Iteration:
        info = self.board.info
        self.readings += 1
        r, signal, offset, upset = _trusted_pair(self.board, axes, averaging)  # upsets re-measured, or flagged
        current = np.array([info.dac_code_to_ma(self.code(a)) for a in axes])
        return _Iteration(r, signal, offset, signal / codes_per_a_per_m_nominal(info), current, upset)

    def _learn_gain(self, axes: tuple[Axis, ...], k: np.ndarray, now: _Iteration, before: _Iteration) -> None:
        """The loop gain from the residual's answer to the last current step (noise-safe steps only)."""
        if now.reading.clipped or before.reading.clipped:
            return
        d_field = k * (now.current_ma - before.current_ma)
        for i, a in enumerate(axes):
            if abs(d_field[i]) >= GAIN_STEP_MIN_A_PER_M:
                g = (now.residual[i] - before.residual[i]) / d_field[i]
                if 0.3 < g < 3.0:
                    self.gain[a] = 0.5 * self.gain.get(a, 1.0) + 0.5 * g
                    if self.temperature_c is not None:
                        self._gain_temperature_c[a] = self.temperature_c

    def _rebase_gains(self, axes: tuple[Axis, ...], temperature_c: float | None) -> None:
        """The loop gain follows the bridge sensitivity (-0.31 %/K, §5.5.7): a gain learned at another
        temperature is carried to this one, so the residual r / g a reading leaves (up to the tolerance)
        is not mis-scaled by 20 % at -40 degC when no current step has re-measured it. The nominal
        tempco is enough: its ±0.05 %/K spread is 3 % of a residual of a few hundredths of an A/m."""
        if temperature_c is None:
            return
        s = kmz52.SENSITIVITY_TEMPCO_PCT_PER_K / 100.0
        for a in axes:
            at = self._gain_temperature_c.get(a)
            if a in self.gain and at is not None and at != temperature_c:
                self.gain[a] *= (1.0 + s * (temperature_c - COIL_REFERENCE_TEMPERATURE_C)) / \
                    (1.0 + s * (at - COIL_REFERENCE_TEMPERATURE_C))
            self._gain_temperature_c[a] = temperature_c

    def _codes_for(self, wanted_ma: np.ndarray) -> tuple[list[int], list[bool]]:
        """DAC codes for the currents, and which of them the coil driver cannot reach."""
        info = self.board.info
        low, high = info.dac_code_range
        raw = [info.ma_to_dac_code(float(c)) for c in wanted_ma]
        codes = [min(high, max(low, c)) for c in raw]
        return codes, [c != r for c, r in zip(codes, raw, strict=True)]

    def _saturation(self, axes: tuple[Axis, ...], k: np.ndarray, wanted_ma: np.ndarray, i: int
                    ) -> FeedbackSaturated:
        info = self.board.info
        return FeedbackSaturated(
            f"axis {axes[i].name.lower()}: the field needs about {abs(float(wanted_ma[i])):.2f} mA, the coil "
            f"driver gives ±{info.dac_full_scale_ma:g} mA (±{k[i] * info.dac_full_scale_ma:.0f} A/m)",
            port=self.board.port)

    def _decide(self, axes: tuple[Axis, ...], k: np.ndarray, it: _Iteration, tolerance: float
                ) -> tuple[str, list[int], np.ndarray, int]:
        """What the loop does after a reading: 'done' (within the tolerance), 'stuck' (a coil at its
        limit wants more; the axis index), 'still' (within one DAC step) or 'step' (set these codes)."""
        gain = np.array([self.gain.get(a, 1.0) for a in axes])
        wanted = it.current_ma - it.residual / (gain * k)
        codes, beyond = self._codes_for(wanted)
        if not it.reading.clipped and np.all(np.abs(it.residual) <= tolerance):
            for i, a in enumerate(axes):  # set what nulls the rest for the next reading, without reading again
                if abs(it.residual[i]) > tolerance / 2 and not beyond[i]:
                    self._set(a, codes[i])
            return "done", codes, wanted, -1
        stuck = [i for i, a in enumerate(axes) if beyond[i] and self.code(a) == codes[i]]
        if stuck:
            return "stuck", codes, wanted, stuck[0]
        if all(codes[i] == self.code(a) for i, a in enumerate(axes)):
            return "still", codes, wanted, -1
        return "step", codes, wanted, -1

    def measure(self, axes: Iterable[Axis] | None = None, averaging: int = 16, *, max_iterations: int | None = None,
                tolerance_a_per_m: float | None = None, raise_saturated: bool = False) -> FieldReading:
        """One field reading through the loop. A field beyond a coil's range comes back flagged
        (the axis in ``clipped``), or raises FeedbackSaturated with ``raise_saturated``."""
        board, info = self.board, self.board.info
        axes = tuple(axes) if axes is not None else info.axes
        if not has_compensation_coils(info, axes):
            raise ProcedureError("an axis reports no compensation coil: measure it with --open-loop", port=board.port)
        temperature = self._temperature()
        self._rebase_gains(axes, temperature)
        at_c = COIL_REFERENCE_TEMPERATURE_C if temperature is None else temperature
        k = np.array([coil_factor_at_a_per_m_per_ma(info.coil_field_factor_a_per_m_per_ma[info.axes.index(a)], at_c,
                                                    self.coil_tempco_pct_per_k.get(a, kmz52.COIL_TEMPCO_PCT_PER_K))
                      for a in axes])
        tolerance = (tolerance_a_per_m or self.tolerance_a_per_m) * math.sqrt(16.0 / averaging)  # noise scales so
        limit = max_iterations or self.max_iterations
        self.measurements += 1
        it = self._read(axes, averaging)
        iterations = 1
        outcome, codes, wanted, stuck = self._decide(axes, k, it, tolerance)
        while outcome == "step" and iterations < limit:
            for i, a in enumerate(axes):
                self._set(a, codes[i])
            before, it = it, self._read(axes, averaging)
            iterations += 1
            self._learn_gain(axes, k, it, before)
            outcome, codes, wanted, stuck = self._decide(axes, k, it, tolerance)
        if outcome == "stuck" and raise_saturated:
            raise self._saturation(axes, k, wanted, stuck)
        converged = outcome == "done" or (outcome == "still" and not it.reading.clipped)
        gain = np.array([self.gain.get(a, 1.0) for a in axes])
        fields = -k * it.current_ma + it.residual / gain
        clipped = tuple(a for i, a in enumerate(axes) if a in it.reading.clipped or (outcome == "stuck" and i == stuck))
        return FieldReading(axes, _floats(fields), _floats(it.signal), _floats(it.offset), True, clipped,
                            it.upset, MeasurementMode.FEEDBACK,
                            _floats(it.current_ma), temperature, iterations, converged)


class CoilTempcoSource(enum.Enum):
    """Where the coil field-factor tempcos a feedback reading was converted with came from."""

    OPTION = "option"  # given by the user (--coil-tempco): beats the record
    CALIBRATION = "calibration"  # the record's measured ones (record format 3); 0.01 for a coil it left null
    NOMINAL = "nominal"  # the note's 0.01 %/K for every coil (§5.5.7)
    NONE = "none"  # no temperature sensor: the coil factor as the board reports it (25 degC), no tempco applied


COIL_TEMPCO_RANGE_PCT_PER_K = COIL_TEMPCO_LIMIT_PCT_PER_K  # the record's: ten times the note's 0.01 %/K is no coil's


class CoilTempcoRefused(ProcedureError):
    """Coil tempcos that cannot be used on this board (its axes, its sensor, out of range)."""

    exit_code = ExitCode.USAGE  # what was asked for cannot be done on this board (README, "Exit codes")


@dataclass(frozen=True)
class CoilTempcos:
    """The coil field-factor tempcos (%/K) a board's feedback loop converts with, per board axis."""

    axes: tuple[Axis, ...]
    pct_per_k: tuple[float, ...] | None  # None: no temperature sensor (source NONE)
    source: CoilTempcoSource
    nominal_axes: tuple[Axis, ...] = ()  # with source CALIBRATION: the coils the record left null (0.01 %/K)

    def measured(self) -> dict[str, float]:
        """{'x': %/K, ...} of the coils whose tempco was given or measured (not the note's figure), for a record."""
        if self.pct_per_k is None or self.source not in (CoilTempcoSource.OPTION, CoilTempcoSource.CALIBRATION):
            return {}
        return {a.name.lower(): v for a, v in zip(self.axes, self.pct_per_k, strict=True)
                if a not in self.nominal_axes}

    def of(self, axis: Axis) -> float | None:
        """The tempco one axis's coil is converted with (None: no tempco applied)."""
        return None if self.pct_per_k is None else self.pct_per_k[self.axes.index(axis)]

    def as_dict(self) -> dict[str, Any]:
        """The output's keys: ``coil_tempco_pct_per_k`` (a list per board axis) and ``coil_tempco_source``."""
        return {"coil_tempco_pct_per_k": None if self.pct_per_k is None else list(self.pct_per_k),
                "coil_tempco_source": self.source.value}

    def metadata(self) -> dict[str, str]:
        """A file's ``# key: value`` lines: the source and one tempco per axis."""
        out = {"coil_tempco_source": self.source.value}
        for a in self.axes:
            value = self.of(a)
            out[f"coil_tempco_{a.name.lower()}_pct_per_k"] = "none" if value is None else f"{value:.6f}"
        if self.nominal_axes:
            out["coil_tempco_nominal_axes"] = "".join(a.name.lower() for a in self.nominal_axes)
        return out

    def text(self) -> str:
        """A short human form: 'coil tempco 0.0105,0.0096 %/K (calibration)'."""
        if self.pct_per_k is None:
            return "coil tempco none (no temperature sensor)"
        return f"coil tempco {','.join(f'{v:.4g}' for v in self.pct_per_k)} %/K ({self.source.value})"


def coil_tempcos_for(info: BoardInfo, record: Any = None, override: dict[Axis, float] | None = None
                     ) -> CoilTempcos:
    """The coil tempcos for a board's feedback loop: ``override`` (one per board axis) > the record's
    measured ones (``measured_coil_tempcos()``, per coil; the note's 0.01 %/K where it left one null) >
    the note's 0.01 %/K. Raises CoilTempcoRefused for a record with a tempco for an axis the board lacks,
    an override that is not one tempco per axis within ±0.1 %/K, or an override on a board without a
    temperature sensor (a record's are then not applied: source NONE)."""
    axes = info.axes
    names = "".join(a.name.lower() for a in axes)
    measured = dict(record.measured_coil_tempcos()) if record is not None else {}
    foreign = sorted(set(measured) - set(names))
    if foreign:
        raise CoilTempcoRefused(f"the calibration holds coil tempcos for axes {''.join(sorted(measured))} but the "
                                f"board has axes {names}: it is not this board's calibration")
    if override is not None:
        if set(override) != set(axes) or not all(abs(v) <= COIL_TEMPCO_RANGE_PCT_PER_K for v in override.values()):
            raise CoilTempcoRefused(f"coil tempcos: give one per axis ({names}), each within "
                                    f"±{COIL_TEMPCO_RANGE_PCT_PER_K:g} %/K (the note's figure is 0.01)")
        if not info.temperature:
            raise CoilTempcoRefused("coil tempcos need the board's temperature sensor, and this board reports none")
        return CoilTempcos(axes, tuple(float(override[a]) for a in axes), CoilTempcoSource.OPTION)
    if not info.temperature:
        return CoilTempcos(axes, None, CoilTempcoSource.NONE)
    if measured:
        return CoilTempcos(axes, tuple(measured.get(a.name.lower(), kmz52.COIL_TEMPCO_PCT_PER_K) for a in axes),
                           CoilTempcoSource.CALIBRATION, tuple(a for a in axes if a.name.lower() not in measured))
    return CoilTempcos(axes, tuple(kmz52.COIL_TEMPCO_PCT_PER_K for _ in axes), CoilTempcoSource.NOMINAL)


def use_coil_tempcos(board: CompassBoard, record: Any = None, override: dict[Axis, float] | None = None
                     ) -> CoilTempcos:
    """Set the board's feedback loop to the coil tempcos of :func:`coil_tempcos_for` (the one place a
    command chooses them); returns them, with their source, for the output."""
    tempcos = coil_tempcos_for(board.info, record, override)
    tracker = feedback_tracker(board)
    tracker.coil_tempco_pct_per_k = {} if tempcos.pct_per_k is None else dict(zip(tempcos.axes, tempcos.pct_per_k,
                                                                                  strict=True))
    tracker.coil_tempcos = tempcos
    return tempcos


def coil_tempcos_in_use(board: CompassBoard) -> CoilTempcos:
    """The coil tempcos the board's feedback loop converts with now (as :func:`use_coil_tempcos` set them;
    the note's 0.01 %/K where nothing did)."""
    info, tracker = board.info, feedback_tracker(board)
    if not info.temperature:
        return CoilTempcos(info.axes, None, CoilTempcoSource.NONE)
    own = tracker.coil_tempco_pct_per_k
    set_by = tracker.coil_tempcos
    if set_by is not None and set_by.pct_per_k is not None and \
            dict(zip(set_by.axes, set_by.pct_per_k, strict=True)) == own:
        return set_by
    if not own:
        return CoilTempcos(info.axes, tuple(kmz52.COIL_TEMPCO_PCT_PER_K for _ in info.axes), CoilTempcoSource.NOMINAL)
    # set directly on the tracker (a benchmark, a test): given, where set
    return CoilTempcos(info.axes, tuple(own.get(a, kmz52.COIL_TEMPCO_PCT_PER_K) for a in info.axes),
                       CoilTempcoSource.OPTION, tuple(a for a in info.axes if a not in own))


class BoardSession:
    """The procedures' state of one board, kept for as long as the caller holds the board (``board.session``).

    ``offsets``: per axis the trusted flip offset and signal and when (board clock) they were read, the
    reference an upset is recognised against; ``feedback``: the feedback loop, once one has run (it starts
    from the currents the board holds). Nothing of it is module-global: a board opened anew starts afresh.
    """

    def __init__(self, board: CompassBoard) -> None:
        self.board = board
        self.offsets: dict[Axis, tuple[float, float, float]] = {}
        self.feedback: FeedbackTracker | None = None

    def tracker(self) -> FeedbackTracker:
        """The feedback loop, made on first use."""
        if self.feedback is None:
            self.feedback = FeedbackTracker(self.board)
        return self.feedback

    def temperature_moved(self) -> None:
        """See :func:`temperature_moved`."""
        self.offsets.clear()
        if self.feedback is not None:
            self.feedback.forget_temperature()


def session_of(board: CompassBoard) -> BoardSession:
    """The board's session (made with the first procedure that needs it, kept on the board the caller holds)."""
    session = board.session
    if not isinstance(session, BoardSession):
        session = board.session = BoardSession(board)
    return session


def feedback_tracker(board: CompassBoard) -> FeedbackTracker:
    """The board's feedback loop, made on first use (starting from the currents the board holds)."""
    return session_of(board).tracker()


def temperature_moved(board: CompassBoard) -> None:
    """The host moved the board's temperature (a chamber step): its next reading takes the flip offset's trusted
    reference afresh (Vo drifts up to 3 µV/V per kelvin: the old one would flag it as an upset) and the feedback
    loop re-reads the temperature, as after an idle spell longer than UPSET_REFERENCE_MAX_AGE_S."""
    session_of(board).temperature_moved()


def release_compensation(board: CompassBoard) -> None:
    """Zero every compensation current the board holds, whoever left it on (one state read)."""
    try:
        state = board.get_state()
    except CompassError:
        return
    for a in board.info.axes:
        if state.dac_codes[int(a)]:
            board.set_compensation(a, 0)


def measure_field(board: CompassBoard, averaging: int = 16, axes: Iterable[Axis] | None = None,
                  mode: MeasurementMode | None = None) -> FieldReading:
    """The field in the board's measurement mode: feedback where it has coils (default), else open loop."""
    mode = resolve_mode(board.info, mode, axes=axes)
    if mode is MeasurementMode.FEEDBACK:
        return feedback_tracker(board).measure(axes, averaging=averaging)
    return read_field(board, averaging=averaging, axes=axes)


@dataclass(frozen=True)
class HeadingReading:
    heading_deg: float
    segment: Segment
    field_a_per_m: tuple[float, ...]
    flip: bool
    tilt_compensated: bool
    pitch_deg: float | None = None
    roll_deg: float | None = None
    clipped: tuple[Axis, ...] = ()
    extra: dict = field(default_factory=dict)
    accel_g: tuple[float, ...] | None = None  # the accelerometer reading the tilt came from

    @property
    def mode(self) -> MeasurementMode:
        return MeasurementMode(self.extra.get("mode", MeasurementMode.OPEN_LOOP.value))
    upset: tuple[Axis, ...] = ()  # a sensor flipped unprompted and stayed suspect after re-measuring

    @property
    def flags(self) -> list[str]:
        """Why this reading is not to be trusted: "upset", "clipped" (empty: nothing known against it)."""
        return (["upset"] if self.upset else []) + (["clipped"] if self.clipped else [])

    def as_dict(self) -> dict:
        out = {"heading_deg": self.heading_deg, "segment": self.segment.name,
               "field_a_per_m": list(self.field_a_per_m), "flip": self.flip,
               "tilt_compensated": self.tilt_compensated, "clipped": [a.name.lower() for a in self.clipped],
               "upset": [a.name.lower() for a in self.upset], "flags": self.flags}
        if self.pitch_deg is not None:
            out["pitch_deg"] = self.pitch_deg
            out["roll_deg"] = self.roll_deg
        out.update(self.extra)
        return out


def read_heading(board: CompassBoard, averaging: int = 16, flip: bool = True,
                 accel_averaging: int = 4, mode: MeasurementMode | None = None) -> HeadingReading:
    """One uncalibrated heading: the field in the board's mode (feedback where it has coils; a reading
    without flipping is open loop), tilt-compensated when the board has z and an accelerometer."""
    info = board.info
    mode = MeasurementMode.OPEN_LOOP if not flip else resolve_mode(info, mode)
    if mode is MeasurementMode.FEEDBACK:
        reading = measure_field(board, averaging=averaging, mode=mode)
    else:
        reading = read_field(board, averaging=averaging, flip=flip)
    extra: dict = {"mode": mode.value}
    if reading.current_ma is not None:
        extra["current_ma"] = list(reading.current_ma)
        extra["feedback_iterations"] = reading.iterations
    b = np.array(reading.field_a_per_m)
    if Axis.Z in info.axes and info.accelerometer:
        accel = board.read_accel(accel_averaging).as_tuple()
        pitch, roll = pitch_roll_deg(accel)
        heading = float(tilt_compensated_heading_deg(b, accel))
        return HeadingReading(heading, segment_of_heading(heading), _floats(b), flip, True, float(pitch),
                              float(roll), reading.clipped, extra, accel_g=tuple(accel), upset=reading.upset)
    if not (b[0] or b[1]):
        why = "the ADC clipped: the field saturates the sensor" if reading.clipped else "no field at all"
        raise ProcedureError(f"no heading: the sensor reads zero on x and y ({why})", port=board.port)
    heading = float(heading_deg(b[0], b[1]))
    return HeadingReading(heading, segment(b[0], b[1]), _floats(b), flip, False, clipped=reading.clipped,
                          extra=extra, upset=reading.upset)
