"""Bench characterisation of a board against the KMZ52's specification (knows nothing of the simulator).

Figures per axis, under the key names `compass-bench mock --describe` uses for the truth:

- offset_<a>_mv_per_v and its repeatability over many flips;
- bridge_to_adc_<a>_mv_per_v_per_ka_per_m: sensor sensitivity x preamp gain (a coil sweep sees
  their product), referred through the board's nominal gain; delta_s_pct between x and y;
  linearity error, onset of saturation, hysteresis, and whether the ADC or the sensor limits;
- noise_<a>_a_per_m (per conversion, RMS), its spectral density and Allan deviation;
- flip effectiveness: the offset error a strong field leaves, before and after a flip;
- sensitivity_tempco_<a>_pct_per_k (and their mean, sensitivity_tempco_pct_per_k) and
  offset_drift_<a>_uv_per_v_per_k when the temperature moves, the data sheet's -0.31 %/K beside;
- closed_loop_scale_tempco_<a>_pct_per_k: the drift of the field measured through the feedback
  loop (eq. 9, the host's 0.01 %/K coil correction applied) on each axis that carries a field,
  and coil_tempco_<a>_pct_per_k, the coil field factor's own tempco it implies, the data sheet's
  0.01 %/K beside (skipped with ``mode=OPEN_LOOP``, `characterise --open-loop`);
- beta_deg and the rotation's delta_s from a stage; and the predicted error budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers import CompassBoard
from firmware_protocol.messages import Axis, Polarity

from . import kmz52
from .budget import budget
from .conditioning import fit_rotation, flip_signal
from .procedures import MeasurementMode, codes_per_a_per_m_nominal, feedback_tracker, read_field, resolve_mode


@dataclass
class Characterisation:
    figures: dict = field(default_factory=dict)
    series: dict = field(default_factory=dict)  # raw data for the CSVs and plots


def _name(axis: Axis) -> str:
    return axis.name.lower()


def _bridge_per_code(board: CompassBoard) -> float:
    """mV/V of bridge signal per ADC code, through the nominal gain."""
    return board.info.code_to_bridge_mv_per_v(1.0)


def offsets(board: CompassBoard, out: Characterisation, repeats: int = 20, averaging: int = 16) -> None:
    per = _bridge_per_code(board)
    readings = []
    for _ in range(repeats):
        r = board.read_flipped(averaging=averaging)
        readings.append(flip_signal(r.set_code, r.reset_code)[1] * per)
    values = np.array(readings)
    for i, axis in enumerate(board.info.axes):
        out.figures[f"offset_{_name(axis)}_mv_per_v"] = float(values[:, i].mean())
        out.figures[f"offset_repeatability_{_name(axis)}_mv_per_v"] = float(values[:, i].std(ddof=1))
    out.series["offsets_mv_per_v"] = values


def coil_sweeps(board: CompassBoard, out: Characterisation, steps: int = 21, averaging: int = 16) -> None:
    """Sweep each coil up and down over the range the front end passes without clipping."""
    info = board.info
    per = _bridge_per_code(board)
    for idx, axis in enumerate(info.axes):
        k = info.coil_field_factor_a_per_m_per_ma[idx]
        if not k > 0:
            continue
        # find the usable current: step out until the ADC clips or the coil's range ends
        limit_ma = info.dac_full_scale_ma * 0.98
        currents = np.linspace(-limit_ma, limit_ma, steps)
        up: list[tuple[float, Any, bool]] = []
        down: list[tuple[float, Any, bool]] = []
        clipped_at: list[float] = []
        for direction, store in ((currents, up), (currents[::-1], down)):
            for current in direction:
                board.set_compensation_ma(axis, float(current))
                r = board.read_flipped([axis], averaging=averaging)
                signal = flip_signal(r.set_code, r.reset_code)[0][0]
                store.append((info.dac_code_to_ma(info.ma_to_dac_code(float(current))), signal, bool(r.clipped)))
                if r.clipped:
                    clipped_at.append(current)
        board.set_compensation(axis, 0)
        board.flip(Polarity.SET)
        up_a, down_a = np.array(up), np.array(down[::-1])
        field = up_a[:, 0] * k
        ok = (up_a[:, 2] == 0) & (np.abs(field - np.median(field)) < 150.0)  # well inside +/-200 A/m
        slope, intercept = np.polyfit(field[ok], up_a[ok, 1], 1)
        fitted = slope * field + intercept
        span = float(np.ptp(up_a[ok, 1]))
        deviation = np.abs(up_a[:, 1] - fitted)
        usable = up_a[:, 2] == 0
        lin = float(np.max(deviation[ok]) / span * 100) if span else math.nan
        onset = [abs(f) for f, d, u in zip(field, deviation, usable) if u and d > 0.01 * abs(slope * f)
                 and abs(f) > 20]
        name = _name(axis)
        out.figures[f"bridge_to_adc_{name}_mv_per_v_per_ka_per_m"] = float(slope * per * 1000.0)
        out.figures[f"linearity_error_{name}_pct"] = lin
        out.figures[f"saturation_onset_{name}_a_per_m"] = float(min(onset)) if onset else None
        out.figures[f"hysteresis_{name}_a_per_m"] = float(np.max(np.abs(up_a[usable, 1] - down_a[usable, 1])) / slope) \
            if usable.any() else None
        out.figures[f"sweep_limit_{name}"] = "adc" if clipped_at else "coil range"
        out.series[f"sweep_{name}"] = np.column_stack([up_a[:, 0], up_a[:, 1], down_a[:, 1]])
    if {"bridge_to_adc_x_mv_per_v_per_ka_per_m", "bridge_to_adc_y_mv_per_v_per_ka_per_m"} <= out.figures.keys():
        sx = out.figures["bridge_to_adc_x_mv_per_v_per_ka_per_m"]
        sy = out.figures["bridge_to_adc_y_mv_per_v_per_ka_per_m"]
        out.figures["delta_s_pct"] = (sy / sx - 1.0) * 100.0


def noise(board: CompassBoard, out: Characterisation, seconds: float = 2.0) -> None:
    """RMS, spectral density and Allan deviation of the flipped signal from a stream."""
    from .streaming import stop_quietly
    config = board.start_stream(flip=True, averaging=1)
    chunks = []
    end = board.clock.monotonic() + seconds
    try:
        while board.clock.monotonic() < end:
            result = board.read_stream_batch(0.05)
            chunks += [b.levels for b in result.batches]
            board.clock.sleep(0.02)
    except BaseException:
        stop_quietly(board)  # Ctrl-C or an error: never leave the board streaming
        raise
    board.stop_stream()
    chunks += [b.levels for b in board.read_stream_batch(0.05).batches]
    if not chunks:
        return
    levels = np.concatenate(chunks).astype(float)
    rate = 1e6 / config.period_us
    for i, axis in enumerate(config.axes):
        name = _name(axis)
        signal = (levels[:, 2 * i] - levels[:, 2 * i + 1]) / 2.0
        slope = out.figures.get(f"bridge_to_adc_{name}_mv_per_v_per_ka_per_m")
        per_a_per_m = (slope / 1000.0 / _bridge_per_code(board)) if slope else codes_per_a_per_m_nominal(board.info)
        t = np.arange(len(signal))
        trend = np.polyval(np.polyfit(t, signal, 1), t)  # a warming board drifts: noise is what is left
        field = (signal - trend) / per_a_per_m
        # the flipped signal averages two conversions: one conversion's noise is sqrt(2) times it
        out.figures[f"noise_{name}_a_per_m"] = float(field.std(ddof=1) * math.sqrt(2.0))
        n = len(field)
        spectrum = np.abs(np.fft.rfft(field * np.hanning(n))) ** 2 / (rate * np.sum(np.hanning(n) ** 2)) * 2
        freqs = np.fft.rfftfreq(n, 1.0 / rate)
        out.figures[f"noise_density_{name}_a_per_m_per_rthz"] = float(np.sqrt(np.median(spectrum[1:])))
        taus, adev = allan_deviation(field, rate)
        out.series[f"spectrum_{name}"] = np.column_stack([freqs[1:], np.sqrt(spectrum[1:])])
        out.series[f"allan_{name}"] = np.column_stack([taus, adev])
    out.figures["stream_rate_per_s"] = rate


def allan_deviation(x: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Non-overlapping Allan deviation at octave-spaced averaging times."""
    taus, devs = [], []
    m = 1
    while len(x) // m >= 4:
        blocks = x[: len(x) // m * m].reshape(-1, m).mean(axis=1)
        devs.append(float(np.sqrt(0.5 * np.mean(np.diff(blocks) ** 2))))
        taus.append(m / rate)
        m *= 2
    return np.array(taus), np.array(devs)


def flip_effectiveness(board: CompassBoard, out: Characterisation, averaging: int = 16) -> None:
    """The offset error a strong field leaves (the coil at full scale), before and after a flip."""
    info = board.info
    for idx, axis in enumerate(info.axes):
        if not info.coil_field_factor_a_per_m_per_ma[idx] > 0:
            continue
        name = _name(axis)
        board.flip(Polarity.SET)
        reference = board.read_raw([axis], averaging=averaging).level_code[0]
        board.set_compensation(axis, info.dac_code_range[1])  # far beyond the linear range
        board.read_raw([axis])
        board.set_compensation(axis, 0)
        before = board.read_raw([axis], averaging=averaging).level_code[0]
        board.flip(Polarity.RESET)
        board.flip(Polarity.SET)
        after = board.read_raw([axis], averaging=averaging).level_code[0]
        per = codes_per_a_per_m_nominal(info)
        out.figures[f"flip_residue_before_{name}_a_per_m"] = float(abs(before - reference) / per)
        out.figures[f"flip_residue_after_{name}_a_per_m"] = float(abs(after - reference) / per)


CLOSED_LOOP_MIN_FIELD_A_PER_M = 5.0  # an axis needs this much field for its scale drift to show


def _closed_loop_probe(board: CompassBoard) -> list[float]:
    """[temperature, field per axis] through the feedback loop, the coils released afterwards."""
    tracker = feedback_tracker(board)
    r = tracker.measure(averaging=64)
    tracker.release()
    return [float(r.temperature_c if r.temperature_c is not None else math.nan), *r.field_a_per_m]


def _closed_loop_tempcos(board: CompassBoard, out: Characterisation, rows: list[list[float]]) -> None:
    data = np.array(rows)
    out.series["closed_loop_probes"] = data
    for i, axis in enumerate(board.info.axes):
        name = _name(axis)
        slope, intercept = np.polyfit(data[:, 0], data[:, 1 + i], 1)
        at_25 = intercept + slope * 25.0
        if abs(at_25) < CLOSED_LOOP_MIN_FIELD_A_PER_M:
            out.figures[f"closed_loop_scale_tempco_{name}_pct_per_k"] = None  # too little field to tell
            out.figures[f"coil_tempco_{name}_pct_per_k"] = None
            continue
        tempco = float(slope / at_25 * 100.0)
        out.figures[f"closed_loop_scale_tempco_{name}_pct_per_k"] = tempco
        out.figures[f"coil_tempco_{name}_pct_per_k"] = kmz52.COIL_TEMPCO_PCT_PER_K - tempco
    out.figures["coil_tempco_datasheet_pct_per_k"] = kmz52.COIL_TEMPCO_PCT_PER_K


def temperature_coefficients(board: CompassBoard, out: Characterisation, probes: int = 12,
                             min_span_k: float = 2.0, closed_loop: bool = True) -> None:
    """Sensitivity and offset against the board's own temperature readings, while it moves; and,
    with ``closed_loop``, the scale drift of the field measured through the feedback loop."""
    info = board.info
    per = _bridge_per_code(board)
    rows, loop_rows = [], []
    step_ma = 1.0
    for _ in range(probes):
        t = board.read_temperature_c() if board.info.temperature else float("nan")
        r0 = board.read_flipped(averaging=16)
        s0, o0 = flip_signal(r0.set_code, r0.reset_code)
        gains = []
        for idx, axis in enumerate(info.axes):
            board.set_compensation_ma(axis, step_ma)
            r1 = board.read_flipped([axis], averaging=16)
            board.set_compensation(axis, 0)
            gains.append((flip_signal(r1.set_code, r1.reset_code)[0][0] - s0[idx]) /
                         (info.coil_field_factor_a_per_m_per_ma[idx] * step_ma))
        rows.append([t] + gains + list(o0 * per))
        if closed_loop:
            loop_rows.append(_closed_loop_probe(board))
        board.clock.sleep(0.5)
    data: np.ndarray = np.array(rows)
    out.series["temperature_probes"] = data
    span = float(np.ptp(data[:, 0]))
    out.figures["temperature_span_k"] = span
    out.figures["sensitivity_tempco_datasheet_pct_per_k"] = kmz52.SENSITIVITY_TEMPCO_PCT_PER_K
    n = len(info.axes)
    if span < min_span_k:
        out.figures["sensitivity_tempco_pct_per_k"] = None
        return
    tempcos = []
    for i, axis in enumerate(info.axes):
        slope, intercept = np.polyfit(data[:, 0], data[:, 1 + i], 1)
        at_25 = intercept + slope * 25.0
        # the probe's field is the coil's, k(T) I: its 0.01 %/K rides on the slope; the data sheet's figure is taken off
        tempcos.append(slope / at_25 * 100.0 - kmz52.COIL_TEMPCO_PCT_PER_K)
        out.figures[f"sensitivity_tempco_{_name(axis)}_pct_per_k"] = float(tempcos[-1])
        drift, _ = np.polyfit(data[:, 0], data[:, 1 + n + i], 1)
        out.figures[f"offset_drift_{_name(axis)}_uv_per_v_per_k"] = float(drift * 1000.0)
    out.figures["sensitivity_tempco_pct_per_k"] = float(np.mean(tempcos))
    if loop_rows:
        _closed_loop_tempcos(board, out, loop_rows)


def rotation(board: CompassBoard, stage, out: Characterisation, steps: int = 36) -> None:
    headings = np.arange(steps) * 360.0 / steps
    vx, vy = [], []
    for h in headings:
        stage.move_to(float(h))
        r = read_field(board, averaging=16)
        vx.append(r.signal_code[0])
        vy.append(r.signal_code[1])
    stage.move_to(0.0)
    fit = fit_rotation(np.array(vx), np.array(vy), headings)
    out.figures["beta_deg"] = fit.beta_deg
    out.figures["rotation_delta_s_pct"] = (1.0 / fit.sensitivity_ratio - 1.0) * 100.0
    out.series["rotation"] = np.column_stack([headings, vx, vy])


def predicted_budget(board: CompassBoard, out: Characterisation) -> None:
    f = out.figures
    kwargs = {}
    amplitude = 18.8 * codes_per_a_per_m_nominal(board.info)  # a typical horizontal field
    rep = [v for k, v in f.items() if k.startswith("offset_repeatability_")]
    if rep:
        kwargs["offset_pct"] = max(rep) / _bridge_per_code(board) / amplitude * 100.0
    if f.get("delta_s_pct") is not None:
        kwargs["ds_pct"] = abs(f["delta_s_pct"])
    if f.get("beta_deg") is not None:
        kwargs["beta_deg"] = abs(f["beta_deg"])
    kwargs["adc_bits"] = board.info.adc_bits
    kwargs["signal_fs_pct"] = min(100.0, amplitude / board.info.adc_max_code * 100.0)
    f["budget"] = budget(**kwargs)


def characterise(board: CompassBoard, stage=None, progress=None, mode: MeasurementMode | None = None
                 ) -> Characterisation:
    """Every figure; ``mode`` None: the closed-loop figures too where the board has coils."""
    out = Characterisation()
    out.figures["serial_number"] = board.info.serial_number
    closed_loop = resolve_mode(board.info, mode) is MeasurementMode.FEEDBACK
    out.figures["mode"] = "feedback" if closed_loop else "open_loop"
    steps = [("offset", lambda: offsets(board, out)), ("coil sweep", lambda: coil_sweeps(board, out)),
             ("noise", lambda: noise(board, out)), ("flip effectiveness", lambda: flip_effectiveness(board, out)),
             ("temperature", lambda: temperature_coefficients(board, out, closed_loop=closed_loop))]
    if stage is not None:
        steps.append(("rotation", lambda: rotation(board, stage, out)))
    steps.append(("budget", lambda: predicted_budget(board, out)))
    for i, (name, step) in enumerate(steps):
        if progress:
            progress(i, len(steps), name)
        step()
    if progress:
        progress(len(steps), len(steps), "done")
    return out
