"""Measurement procedures: a board (through drivers/) and the pure algorithms, orchestrated.

Nothing here knows of the simulator: these run the same on a real board.
"""

from __future__ import annotations

import enum
import math
import weakref
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from drivers import CompassBoard, CompassError
from drivers.board import BoardInfo
from firmware_protocol.messages import Axis, Polarity

from . import kmz52
from .conditioning import bridge_to_field_a_per_m, flip_signal, refresh_signal
from .direction import Segment, heading_deg, segment, segment_of_heading
from .feedback import PIController, field_from_feedback_a_per_m
from .tilt import pitch_roll_deg, tilt_compensated_heading_deg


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


_LAST_OFFSET: weakref.WeakKeyDictionary[CompassBoard, dict] = weakref.WeakKeyDictionary()
UPSET_MIN_CODES = 50.0
UPSET_SIGNAL_FRACTION = 0.25


def _upset_axes(board: CompassBoard, axes: tuple[Axis, ...], signal: np.ndarray, offset: np.ndarray
                ) -> tuple[Axis, ...]:
    """Axes whose flip offset Vo jumped since the last reading.

    Vo drifts slowly (µV/V per kelvin); a sensor that flips unprompted between the SET and
    the RESET sample makes both read the same polarity, and Vo jumps by about the signal.
    """
    last = _LAST_OFFSET.setdefault(board, {})
    out = []
    for i, axis in enumerate(axes):
        previous = last.get(axis)
        if previous is not None:
            prev_offset, prev_signal = previous
            threshold = max(UPSET_MIN_CODES, UPSET_SIGNAL_FRACTION * abs(prev_signal))
            if abs(offset[i] - prev_offset) > threshold:
                out.append(axis)
                continue  # keep the trusted reference
        last[axis] = (float(offset[i]), float(signal[i]))
    return tuple(out)


def read_field(board: CompassBoard, averaging: int = 16, flip: bool = True,
               axes: Iterable[Axis] | None = None) -> FieldReading:
    """Open-loop field per axis: offset cancelled by flipping (eq. 4, 5), or one polarity.

    Coil currents a feedback loop left on in this process are switched off first, so an
    open-loop reading never carries a coil field (:func:`release_compensation` for a board
    another process may have left energised).
    """
    info = board.info
    tracker = _TRACKERS.get(board)
    if tracker is not None:
        tracker.release()
    if flip:
        r = board.read_flipped(axes, averaging=averaging)
        signal, offset = flip_signal(r.set_code, r.reset_code)
        return FieldReading(r.axes, _floats(codes_to_field_a_per_m(info, signal)), _floats(signal),
                            _floats(offset), True, r.clipped, _upset_axes(board, r.axes, signal, offset))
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
                     max_iterations: int = 40, tolerance_a_per_m: float = 0.02, gain: float = 0.8,
                     leave_compensation: bool = False) -> FeedbackResult:
    """Closed-loop field measurement: null each flipped bridge signal with its coil current.

    The loop needs only the sign and rough size of its gain; the result does not depend
    on the bridge sensitivity (eq. 9), only on the coil's field factor. A field beyond
    the coil's range raises FeedbackSaturated naming the axis and the current it needed.
    """
    info = board.info
    axes = tuple(axes) if axes is not None else info.axes
    factors = {a: info.coil_field_factor_a_per_m_per_ma[info.axes.index(a)] for a in axes}
    for a, k in factors.items():
        if not k > 0:
            raise ProcedureError(f"axis {a.name.lower()} reports no compensation coil", port=board.port)
    per_code = codes_per_a_per_m_nominal(info)
    controllers = {a: PIController(gain / factors[a], limit_ma=info.dac_full_scale_ma) for a in axes}
    residual = np.zeros(len(axes))
    codes = [0] * len(axes)
    converged = False
    iterations = 0
    try:
        for iterations in range(1, max_iterations + 1):
            reading = board.read_flipped(axes, averaging=averaging)
            if reading.clipped:
                raise ProcedureError(f"ADC clipped on {','.join(a.name.lower() for a in reading.clipped)} "
                                     f"during feedback: a field far beyond the sensor's range?", port=board.port)
            signal, _ = flip_signal(reading.set_code, reading.reset_code)
            residual = signal / per_code
            steps = []
            for i, a in enumerate(axes):
                current = controllers[a].update(float(residual[i]))
                code = info.ma_to_dac_code(current)
                steps.append(abs(code - codes[i]))
                codes[i] = code
                board.set_compensation(a, code)
            saturated = [a for a in axes if controllers[a].saturated]
            if saturated and iterations >= 3:
                a = saturated[0]
                need = controllers[a].current_ma - controllers[a].ki_ma_per_a_per_m * float(residual[axes.index(a)])
                raise FeedbackSaturated(
                    f"axis {a.name.lower()}: the field needs about {abs(need):.2f} mA, the coil driver gives "
                    f"±{info.dac_full_scale_ma:g} mA (±{factors[a] * info.dac_full_scale_ma:.0f} A/m)",
                    port=board.port)
            if not saturated and (np.all(np.abs(residual) < tolerance_a_per_m) or max(steps) == 0):
                converged = True
                break
        final = board.read_flipped(axes, averaging=averaging)
        residual = flip_signal(final.set_code, final.reset_code)[0] / per_code
    finally:
        if not leave_compensation:
            for a in axes:
                board.set_compensation(a, 0)
    currents = tuple(info.dac_code_to_ma(c) for c in codes)
    fields = tuple(field_from_feedback_a_per_m(currents[i], factors[a], float(residual[i]))
                   for i, a in enumerate(axes))
    return FeedbackResult(axes, fields, currents, tuple(codes), tuple(float(r) for r in residual), iterations,
                          converged)


COIL_REFERENCE_TEMPERATURE_C = 25.0  # the board reports its coils' field factor at this temperature
TEMPERATURE_EVERY_S = 1.0  # the feedback loop re-reads the board temperature this often
FEEDBACK_TOLERANCE_A_PER_M = 0.02  # residual left in the loop at averaging 16 (x sqrt(16/averaging) otherwise)
FEEDBACK_MAX_ITERATIONS = 12


def coil_factor_at_a_per_m_per_ma(factor_25_a_per_m_per_ma: float, temperature_c: float) -> float:
    """The coil's field factor at a temperature, from the note's 0.01 %/K (§5.5.7)."""
    dt = temperature_c - COIL_REFERENCE_TEMPERATURE_C
    return factor_25_a_per_m_per_ma * (1.0 + kmz52.COIL_TEMPCO_PCT_PER_K / 100.0 * dt)


class FeedbackTracker:
    """Electro-magnetic feedback that tracks (AN00022 §5.3, eq. 9): one per board.

    Each reading starts from the currents the last one left, so a field that moved a
    little costs one or two bridge readings, not a settling from zero. Per axis: read the
    flipped residual r (nominal A/m), the field is H = -k(T) I + r / g, where g is the
    loop gain (bridge scale over nominal) the tracker measures from its own current
    steps; done when |r| is within the tolerance, else I -= r / (g k) and read again. The
    result depends on the coil's field factor k(T) (0.01 %/K, corrected with the board's
    temperature sensor), not on the bridge sensitivity (-0.31 %/K): r is nulled.
    """

    def __init__(self, board: CompassBoard, tolerance_a_per_m: float = FEEDBACK_TOLERANCE_A_PER_M,
                 max_iterations: int = FEEDBACK_MAX_ITERATIONS, temperature_every_s: float = TEMPERATURE_EVERY_S
                 ) -> None:
        self.board = board
        self.tolerance_a_per_m = tolerance_a_per_m
        self.max_iterations = max_iterations
        self.temperature_every_s = temperature_every_s
        self.codes: dict[Axis, int] = {}
        self.gain: dict[Axis, float] = {}
        self.temperature_c: float | None = None
        self._temperature_at = -math.inf
        self.readings = 0  # bridge readings taken, for the rate figures
        self.measurements = 0
        try:  # a board another process left energised: start from what it holds
            state = board.get_state()
            for a in board.info.axes:
                self.codes[a] = int(state.dac_codes[int(a)])
        except CompassError:
            pass

    def release(self) -> None:
        """Switch off every coil current this tracker left on (the next reading starts from zero)."""
        for axis, code in self.codes.items():
            if code:
                self.board.set_compensation(axis, 0)
                self.codes[axis] = 0

    def _nudge(self, axes: tuple[Axis, ...], wanted_ma: np.ndarray, which: np.ndarray) -> None:
        """Set the currents that null what this reading left, without reading again: the next reading
        starts at the null (the reading just taken stands: it was made at the old currents)."""
        info = self.board.info
        low, high = info.dac_code_range
        for i, a in enumerate(axes):
            code = min(high, max(low, info.ma_to_dac_code(float(wanted_ma[i]))))
            if which[i] and code != self.codes.get(a, 0):
                self.board.set_compensation(a, code)
                self.codes[a] = code

    def _temperature(self) -> float:
        now = self.board.clock.monotonic()
        if self.temperature_c is None or now - self._temperature_at >= self.temperature_every_s:
            self.temperature_c = self.board.read_temperature_c()
            self._temperature_at = now
        return self.temperature_c

    def measure(self, axes: Iterable[Axis] | None = None, averaging: int = 16) -> FieldReading:
        board, info = self.board, self.board.info
        axes = tuple(axes) if axes is not None else info.axes
        for a in axes:
            if not info.coil_field_factor_a_per_m_per_ma[info.axes.index(a)] > 0:
                raise ProcedureError(f"axis {a.name.lower()} reports no compensation coil: measure it with "
                                     f"--open-loop", port=board.port)
        temperature = self._temperature()
        k = np.array([coil_factor_at_a_per_m_per_ma(info.coil_field_factor_a_per_m_per_ma[info.axes.index(a)],
                                                     temperature) for a in axes])
        per_code = codes_per_a_per_m_nominal(info)
        low, high = info.dac_code_range
        tolerance = self.tolerance_a_per_m * math.sqrt(16.0 / averaging)  # the noise scales so
        self.measurements += 1
        previous: tuple[np.ndarray, np.ndarray] | None = None  # (residual, current) of the last iteration
        iterations = 0
        converged = False
        while True:
            iterations += 1
            self.readings += 1
            r = board.read_flipped(axes, averaging=averaging)
            signal, offset = flip_signal(r.set_code, r.reset_code)
            residual = signal / per_code
            current = np.array([info.dac_code_to_ma(self.codes.get(a, 0)) for a in axes])
            if previous is not None:  # the loop gain, from the residual's answer to the current step
                d_field = k * (current - previous[1])
                for i, a in enumerate(axes):
                    if abs(d_field[i]) >= 0.5 and not r.clipped:
                        g = (residual[i] - previous[0][i]) / d_field[i]
                        if 0.3 < g < 3.0:
                            self.gain[a] = 0.5 * self.gain.get(a, 1.0) + 0.5 * g
            gain = np.array([self.gain.get(a, 1.0) for a in axes])
            fields = -k * current + residual / gain
            if not r.clipped and np.all(np.abs(residual) <= tolerance):
                converged = True
                self._nudge(axes, current - residual / (gain * k), np.abs(residual) > tolerance / 2)
                break
            wanted = current - residual / (gain * k)
            raw_codes = [info.ma_to_dac_code(float(c)) for c in wanted]
            codes = [min(high, max(low, c)) for c in raw_codes]
            stuck = [a for i, a in enumerate(axes) if raw_codes[i] != codes[i] and self.codes.get(a, 0) == codes[i]]
            if stuck:  # the coil is at its limit and the field wants more
                i = axes.index(stuck[0])
                raise FeedbackSaturated(
                    f"axis {stuck[0].name.lower()}: the field needs about {abs(float(wanted[i])):.2f} mA, the coil "
                    f"driver gives ±{info.dac_full_scale_ma:g} mA (±{k[i] * info.dac_full_scale_ma:.0f} A/m)",
                    port=board.port)
            if all(codes[i] == self.codes.get(a, 0) for i, a in enumerate(axes)):
                converged = not r.clipped  # within one DAC step: as close as the loop gets
                break
            if iterations >= self.max_iterations:
                break
            previous = (residual, current)
            for i, a in enumerate(axes):
                if codes[i] != self.codes.get(a, 0):
                    board.set_compensation(a, codes[i])
                    self.codes[a] = codes[i]
        return FieldReading(axes, _floats(fields), _floats(signal), _floats(offset), True, r.clipped,
                            _upset_axes(board, axes, signal, offset), MeasurementMode.FEEDBACK,
                            _floats(current), temperature, iterations, converged)


_TRACKERS: "weakref.WeakKeyDictionary[CompassBoard, FeedbackTracker]" = weakref.WeakKeyDictionary()


def feedback_tracker(board: CompassBoard) -> FeedbackTracker:
    """The board's feedback loop, made on first use (starting from the currents the board holds)."""
    tracker = _TRACKERS.get(board)
    if tracker is None:
        tracker = _TRACKERS[board] = FeedbackTracker(board)
    return tracker


def release_compensation(board: CompassBoard) -> None:
    """Zero every compensation current the board holds, whoever left it on (one state read)."""
    tracker = _TRACKERS.get(board)
    if tracker is not None:
        tracker.release()
        return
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

    def as_dict(self) -> dict:
        out = {"heading_deg": self.heading_deg, "segment": self.segment.name,
               "field_a_per_m": list(self.field_a_per_m), "flip": self.flip,
               "tilt_compensated": self.tilt_compensated, "clipped": [a.name.lower() for a in self.clipped]}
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
                              float(roll), reading.clipped, extra, accel_g=tuple(accel))
    heading = float(heading_deg(b[0], b[1]))
    return HeadingReading(heading, segment(b[0], b[1]), _floats(b), flip, False, clipped=reading.clipped,
                          extra=extra)
