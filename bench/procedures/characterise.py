"""Bench characterisation of a board against the KMZ52's specification (knows nothing of the simulator).

Figures per axis, under the key names `compass-bench mock --describe` uses for the truth (the
rotation's too: describe gives what a rotation sees through the simulated soft iron):

- offset_<a>_mv_per_v and its repeatability over many flips;
- bridge_to_adc_<a>_mv_per_v_per_ka_per_m: sensor sensitivity x preamp gain (a coil sweep sees
  their product), referred through the board's nominal gain; delta_s_pct between x and y;
  linearity error, onset of saturation, hysteresis, and whether the ADC or the sensor limits;
- noise_<a>_a_per_m (RMS per conversion), noise_flipped_<a>_a_per_m (RMS of the flipped signal,
  two conversions), and the flipped signal's spectral density (Welch) and Allan deviation;
- flip effectiveness: the offset error a strong field leaves, before and after a flip;
- sensitivity_tempco_<a>_pct_per_k (and their mean, sensitivity_tempco_pct_per_k) and
  offset_drift_<a>_uv_per_v_per_k when the temperature moves, the data sheet's -0.31 %/K beside;
- closed_loop_scale_tempco_<a>_pct_per_k: the drift of the field measured through the feedback
  loop (eq. 9, the host's 0.01 %/K coil correction applied) on each axis that carries a field,
  and coil_tempco_<a>_pct_per_k, the coil field factor's own tempco it implies, the data sheet's
  0.01 %/K beside (skipped with ``mode=OPEN_LOOP``, `characterise --open-loop`);
- from a stage: beta_incl_soft_iron_deg and rotation_delta_s_incl_soft_iron_pct (the sensors behind
  the board's soft iron, which a rotation cannot tell apart), and soft_iron_delta_s_pct, the
  rotation's amplitude ratio over the coil sweeps' (the soft iron's share of it);
- the predicted error budget, with the inputs each term used;
- the traceability (date, station, operator, port, board, firmware and software versions) and the
  board's temperature at every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bench.algorithms import kmz52
from bench.algorithms.budget import budget
from bench.algorithms.conditioning import fit_rotation, flip_signal
from bench.procedures.measure import (
    MeasurementMode,
    codes_per_a_per_m_nominal,
    coil_tempcos_from_probes,
    feedback_tracker,
    read_field,
    resolve_mode,
)
from drivers import CompassBoard
from firmware_protocol.messages import Axis, Polarity


@dataclass
class Characterisation:
    figures: dict = field(default_factory=dict)
    series: dict = field(default_factory=dict)  # raw data for the CSVs and plots
    trace: dict = field(default_factory=dict)  # who, what, when: board, firmware, software, port, date
    temperature_log: list = field(default_factory=list)  # (seconds since the start, degC, step)
    step: str = ""  # the step running, for the temperature log
    started_s: float | None = None

    def note_temperature(self, board: CompassBoard, temperature_c: float | None = None) -> None:
        """Log the board's temperature now (read from it unless given); nothing without a sensor."""
        if not board.info.temperature:
            return
        now = board.clock.monotonic()
        if self.started_s is None:
            self.started_s = now
        t = board.read_temperature_c() if temperature_c is None else temperature_c
        self.temperature_log.append((now - self.started_s, float(t), self.step))


def _utc_now() -> str:
    import datetime as _dt
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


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
        # the residual from the straight line, in A/m: linearity (its shape) and hysteresis (up against down)
        out.series[f"sweep_{name}"] = np.column_stack([up_a[:, 0], field, up_a[:, 1], down_a[:, 1],
                                                       (up_a[:, 1] - fitted) / slope, (down_a[:, 1] - fitted) / slope,
                                                       up_a[:, 2], down_a[:, 2]])
    if {"bridge_to_adc_x_mv_per_v_per_ka_per_m", "bridge_to_adc_y_mv_per_v_per_ka_per_m"} <= out.figures.keys():
        sx = out.figures["bridge_to_adc_x_mv_per_v_per_ka_per_m"]
        sy = out.figures["bridge_to_adc_y_mv_per_v_per_ka_per_m"]
        out.figures["delta_s_pct"] = (sy / sx - 1.0) * 100.0


WELCH_SEGMENT_SAMPLES = 256  # Welch segment: 128 ms at 2000 samples/s, 7.8 Hz resolution
WELCH_SKIP_BINS = 2  # the lowest bins, which each segment's detrend and the Hann window attenuate


def contiguous_runs(counter: np.ndarray) -> list[slice]:
    """Slices of ``counter`` (the stream's sample numbers) without a gap: a dropped sample splits a run."""
    c = np.asarray(counter, dtype=np.int64)
    if len(c) == 0:
        return []
    breaks = np.flatnonzero(np.diff(c) != 1) + 1
    edges = [0, *breaks.tolist(), len(c)]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]


def detrend_linear(x: np.ndarray) -> np.ndarray:
    """``x`` less its least-squares straight line (a warming board drifts: noise is what is left)."""
    if len(x) < 3:
        return x - np.mean(x)
    t = np.arange(len(x), dtype=float)
    return x - np.polyval(np.polyfit(t, x, 1), t)


def welch_psd(runs: list[np.ndarray], rate_hz: float, segment: int = WELCH_SEGMENT_SAMPLES
              ) -> tuple[np.ndarray, np.ndarray, int]:
    """One-sided power spectral density by Welch's method: (frequencies, PSD, segments averaged).

    Each gap-free run is cut into Hann-windowed segments of ``segment`` samples overlapping by
    half, each detrended (a straight line off); the PSD is the mean of the segments'
    periodograms, 2 |X(f)|^2 / (rate sum(w^2)) (DC and Nyquist not doubled), in unit^2/Hz: the
    variance of white noise is its integral from 0 to rate/2. The mean, not the median: the
    periodogram of noise is exponentially distributed, its median ln 2 of its mean.
    """
    window = np.hanning(segment)
    scale = rate_hz * float(np.sum(window ** 2))
    total, count = np.zeros(segment // 2 + 1), 0
    step = segment // 2
    for x in runs:
        for start in range(0, len(x) - segment + 1, step):
            spectrum = np.abs(np.fft.rfft(detrend_linear(x[start:start + segment]) * window)) ** 2 / scale
            spectrum[1:-1] *= 2.0  # one-sided: the negative frequencies' power folded in
            total += spectrum
            count += 1
    freqs = np.fft.rfftfreq(segment, 1.0 / rate_hz)
    return freqs, (total / count if count else total * math.nan), count


def white_density(freqs: np.ndarray, psd: np.ndarray) -> float:
    """sqrt of the mean PSD from the WELCH_SKIP_BINS-th bin to below Nyquist: a white floor's density."""
    band = psd[WELCH_SKIP_BINS:-1]
    return float(np.sqrt(np.mean(band))) if len(band) else math.nan


def _stream(board: CompassBoard, seconds: float):
    from bench.procedures.streaming import stop_quietly
    config = board.start_stream(flip=True, averaging=1)
    batches = []
    end = board.clock.monotonic() + seconds
    try:
        while board.clock.monotonic() < end:
            batches += board.read_stream_batch(0.05).batches
            board.clock.sleep(0.02)
    except BaseException:
        stop_quietly(board)  # Ctrl-C or an error: never leave the board streaming
        raise
    board.stop_stream()
    batches += board.read_stream_batch(0.05).batches
    return config, batches


def noise(board: CompassBoard, out: Characterisation, seconds: float = 2.0) -> None:
    """Noise of each axis from a flipped stream (one SET and one RESET conversion per sample).

    - noise_<a>_a_per_m: RMS per conversion (one ADC conversion of one polarity), the flipped
      signal's RMS times sqrt(2): the flipped signal (SET - RESET)/2 averages two conversions;
    - noise_flipped_<a>_a_per_m: RMS of the flipped signal itself, at the stream's rate;
    - noise_density_<a>_a_per_m_per_rthz: one-sided amplitude spectral density of the flipped
      signal, A/m/sqrt(Hz), by Welch averaging (:func:`welch_psd`) over the white floor
      (:func:`white_density`); for white noise it is noise_flipped * sqrt(2 / rate), i.e.
      noise per conversion / sqrt(rate);
    - the Allan deviation of the flipped signal (not detrended: drift shows at long times).

    Each run of samples without a gap (a dropped sample starts a new one) is detrended by a
    straight line on its own, so a warming board's drift and a gap do not count as noise.
    """
    config, batches = _stream(board, seconds)
    if not batches:
        return
    levels = np.concatenate([b.levels for b in batches]).astype(float)
    counter = np.concatenate([b.counter for b in batches]).astype(np.int64)
    temperature = np.concatenate([b.temperature_centi_c for b in batches]).astype(float) / 100.0
    runs = contiguous_runs(counter)
    rate = 1e6 / config.period_us
    for i, axis in enumerate(config.axes):
        name = _name(axis)
        signal = (levels[:, 2 * i] - levels[:, 2 * i + 1]) / 2.0
        slope = out.figures.get(f"bridge_to_adc_{name}_mv_per_v_per_ka_per_m")
        per_a_per_m = (slope / 1000.0 / _bridge_per_code(board)) if slope else codes_per_a_per_m_nominal(board.info)
        field = signal / per_a_per_m
        pieces = [detrend_linear(field[r]) for r in runs if r.stop - r.start >= 3]
        residual = np.concatenate(pieces) if pieces else field - field.mean()
        flipped_rms = float(np.sqrt(np.sum(residual ** 2) / max(len(residual) - 2 * len(pieces), 1)))
        out.figures[f"noise_{name}_a_per_m"] = flipped_rms * math.sqrt(2.0)
        out.figures[f"noise_flipped_{name}_a_per_m"] = flipped_rms
        longest = max(runs, key=lambda r: r.stop - r.start)
        segment = WELCH_SEGMENT_SAMPLES
        while segment > 16 and segment > longest.stop - longest.start:
            segment //= 2  # a short record: shorter segments, coarser resolution
        freqs, psd, segments = welch_psd([field[r] for r in runs], rate, segment)
        out.figures[f"noise_density_{name}_a_per_m_per_rthz"] = white_density(freqs, psd)
        taus, adev = allan_deviation(field[longest], rate)
        out.series[f"spectrum_{name}"] = np.column_stack([freqs[1:], np.sqrt(psd[1:])])
        out.series[f"allan_{name}"] = np.column_stack([taus, adev])
    out.figures["noise_welch_segments"] = segments
    out.figures["noise_welch_resolution_hz"] = rate / segment
    out.figures["noise_samples"] = int(len(counter))
    out.figures["noise_gaps"] = len(runs) - 1
    out.figures["stream_rate_per_s"] = rate
    out.note_temperature(board, temperature_c=float(np.mean(temperature)) if board.info.temperature else None)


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


def _closed_loop_probe(board: CompassBoard) -> list[float]:
    """[temperature, field per axis] through the feedback loop, the coils released afterwards."""
    tracker = feedback_tracker(board)
    r = tracker.measure(averaging=64)
    tracker.release()
    return [float(r.temperature_c if r.temperature_c is not None else math.nan), *r.field_a_per_m]


def _closed_loop_tempcos(board: CompassBoard, out: Characterisation, rows: list[list[float]],
                         min_span_k: float) -> None:
    """The closed loop's scale drift per axis and the coil tempco it implies: one calculation, the chamber
    run's (bench.procedures.measure.coil_tempcos_from_probes), over this run's shorter span."""
    data = np.array(rows)
    out.series["closed_loop_probes"] = data
    tempcos = coil_tempcos_from_probes(data[:, 0], data[:, 1:], min_span_k=min_span_k)
    for axis, coil in zip(board.info.axes, tempcos, strict=True):
        name = _name(axis)
        # the loop's relative drift is the host's 0.01 %/K minus the coil's own; None: too little field to tell
        out.figures[f"closed_loop_scale_tempco_{name}_pct_per_k"] = (
            None if coil is None else kmz52.COIL_TEMPCO_PCT_PER_K - coil)
        out.figures[f"coil_tempco_{name}_pct_per_k"] = coil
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
        out.note_temperature(board, t)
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
        _closed_loop_tempcos(board, out, loop_rows, min_span_k)


def rotation(board: CompassBoard, stage, out: Characterisation, steps: int = 36) -> None:
    """β and ΔS from a turn on a stage: the phase and amplitude ratio of Vy and Vx (§5.3, §5.4).

    What a level rotation sees is the sensors behind whatever soft iron the board carries: a
    symmetric soft-iron matrix W adds about 2 W_xy to β and W_yy / W_xx to the amplitude
    ratio, and no rotation can tell them from the sensors' own. So the figures are named
    ``..._incl_soft_iron_...``. ΔS is separated where the coil sweeps measured each sensor
    chain's own sensitivity (the coils sit on the die, inside any soft iron):
    ``soft_iron_delta_s_pct`` is the rotation's ratio over the coils'. β is not separable
    without a reference free of soft iron (the board out of its housing).

    The turn is made there and back and each heading's two readings averaged: a sensitivity
    drifting linearly in time (a warming board, -0.31 %/K open loop) then scales every heading
    alike instead of leaking into the phase and the amplitude ratio.
    """
    headings = np.arange(steps) * 360.0 / steps
    readings: dict[int, list] = {i: [] for i in range(steps)}
    for i in [*range(steps), *reversed(range(steps))]:
        stage.move_to(float(headings[i]))
        r = read_field(board, averaging=16)
        readings[i].append([*r.signal_code[:2], *r.field_a_per_m[:2]])
        if len(readings[i]) == 1 and i in (0, steps - 1):
            out.note_temperature(board)
    stage.move_to(0.0)
    if board.info.temperature:
        f_t = [c for _, c, step in out.temperature_log if step == out.step]
        if f_t:  # the temperature ΔS and β hold at: the sensors' tempcos differ a little
            out.figures["rotation_temperature_c"] = float(np.mean([*f_t, board.read_temperature_c()]))
    mean = np.array([np.mean(readings[i], axis=0) for i in range(steps)])
    vx, vy, fx, fy = mean.T
    fit = fit_rotation(vx, vy, headings)
    f = out.figures
    f["beta_incl_soft_iron_deg"] = fit.beta_deg
    f["rotation_delta_s_incl_soft_iron_pct"] = (1.0 / fit.sensitivity_ratio - 1.0) * 100.0
    coil = f.get("delta_s_pct")
    if coil is not None:
        f["soft_iron_delta_s_pct"] = ((1.0 + f["rotation_delta_s_incl_soft_iron_pct"] / 100.0)
                                      / (1.0 + coil / 100.0) - 1.0) * 100.0
    out.series["rotation"] = np.column_stack([headings, vx, vy, fx, fy])


def predicted_budget(board: CompassBoard, out: Characterisation) -> None:
    """The error budget (§10, Table 2) of this board uncorrected, with ``inputs`` saying what each term used.

    With a rotation, ΔS and β are the rotation's, soft iron included (what a heading of the board
    as built sees); without one, ΔS is the coil sweeps' (the sensor chains' own) and β is left out.
    """
    f = out.figures
    kwargs = {}
    inputs: dict[str, Any] = {}
    amplitude = 18.8 * codes_per_a_per_m_nominal(board.info)  # a typical horizontal field
    rep = [v for k, v in f.items() if k.startswith("offset_repeatability_")]
    if rep:
        kwargs["offset_pct"] = max(rep) / _bridge_per_code(board) / amplitude * 100.0
        inputs["offset_pct"] = {"value": kwargs["offset_pct"], "source": "offset repeatability over flips, "
                                "the worse axis, against an 18.8 A/m horizontal field"}
    if f.get("rotation_delta_s_incl_soft_iron_pct") is not None:
        kwargs["ds_pct"] = abs(f["rotation_delta_s_incl_soft_iron_pct"])
        inputs["ds_pct"] = {"value": kwargs["ds_pct"], "source": "rotation_delta_s_incl_soft_iron_pct "
                            "(the rotation, soft iron included)"}
    elif f.get("delta_s_pct") is not None:
        kwargs["ds_pct"] = abs(f["delta_s_pct"])
        inputs["ds_pct"] = {"value": kwargs["ds_pct"], "source": "delta_s_pct (the coil sweeps: the sensor "
                            "chains' own, no soft iron)"}
    if f.get("beta_incl_soft_iron_deg") is not None:
        kwargs["beta_deg"] = abs(f["beta_incl_soft_iron_deg"])
        inputs["beta_deg"] = {"value": kwargs["beta_deg"], "source": "beta_incl_soft_iron_deg (the rotation, "
                              "soft iron included: the sensors' own beta is not separated)"}
    else:
        inputs["beta_deg"] = {"value": None, "source": "not measured (no --stage): no non-orthogonality term"}
    kwargs["adc_bits"] = board.info.adc_bits
    kwargs["signal_fs_pct"] = min(100.0, amplitude / board.info.adc_max_code * 100.0)
    inputs["quantisation"] = {"value": kwargs["signal_fs_pct"], "source": f"{board.info.adc_bits}-bit ADC, an "
                              "18.8 A/m field's share of full scale (%)"}
    f["budget"] = {**budget(**kwargs), "inputs": inputs}


def traceability(board: CompassBoard, *, station: str = "", operator: str = "", stage: str = "") -> dict:
    """Who measured what, when, with what: the head of every characterisation report."""
    import datetime as _dt

    from bench import __version__
    info = board.info
    return {"date_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"), "station": station or "-",
            "operator": operator or "-", "port": str(board.port), "board_serial": info.serial_number,
            "firmware_version": info.firmware_version, "protocol_version": info.protocol_version,
            "software_version": f"compass-bench {__version__}", "stage": stage or "none",
            "limits_version": "none applied: characterisation judges no limits; the KMZ52 figures beside are "
                              "AN00022's (Table 1, §5.1, §5.5.7)"}


def characterise(board: CompassBoard, stage=None, progress=None, mode: MeasurementMode | None = None, *,
                 station: str = "", operator: str = "", stage_name: str = "") -> Characterisation:
    """Every figure; ``mode`` None: the closed-loop figures too where the board has coils."""
    out = Characterisation()
    out.trace = traceability(board, station=station, operator=operator,
                             stage=stage_name or ("" if stage is None else type(stage).__name__))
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
        out.step = name
        out.note_temperature(board)
        step()
    out.step = "end"
    out.note_temperature(board)
    out.trace["finished_utc"] = _utc_now()
    if progress:
        progress(len(steps), len(steps), "done")
    return out
