"""The characterisation's files: report.html (every plot embedded), figures.json, and the raw CSVs.

The report opens with its traceability (date, station, operator, port, board serial, firmware and
software versions, limits version); every figure has its unit, what it is, and the KMZ52 data
sheet's figure as AN00022 quotes it (or says that the note states none).
"""

from __future__ import annotations

import html
import io
import json
import math
from pathlib import Path

import numpy as np

from bench.common.output import make_dir, write_atomic
from bench.procedures.characterise import Characterisation
from bench.reports.report import STYLE, _png_data

TEMPERATURE_PLOT_MIN_SPAN_K = 0.05  # a temperature that moved less is stated, not plotted

_CSV_HEADERS = {
    "sweep": "current_ma,field_a_per_m,signal_up_code,signal_down_code,residual_up_a_per_m,residual_down_a_per_m,"
             "clipped_up,clipped_down",
    "spectrum": "frequency_hz,density_a_per_m_per_rthz",
    "allan": "tau_s,allan_deviation_a_per_m",
    "rotation": "heading_deg,vx_code,vy_code,hx_a_per_m,hy_a_per_m",
    "offsets": "offset_x_mv_per_v,offset_y_mv_per_v,offset_z_mv_per_v",
    "temperature_probes": "temperature_c,gain_per_axis...,offset_mv_per_v_per_axis...",
    "closed_loop_probes": "temperature_c,field_a_per_m_per_axis...",
    "temperature_log": "elapsed_s,temperature_c,step",
}

# (suffix, unit): the longest suffix that matches a figure's name gives its unit
_UNITS = (
    ("_mv_per_v_per_ka_per_m", "(mV/V)/(kA/m)"), ("_a_per_m_per_rthz", "A/m/√Hz"), ("_uv_per_v_per_k", "µV/V/K"),
    ("_pct_per_k", "%/K"), ("_mv_per_v", "mV/V"), ("_a_per_m", "A/m"), ("_pct", "%"), ("_deg", "°"),
    ("_per_s", "1/s"), ("_hz", "Hz"), ("_span_k", "K"), ("_temperature_c", "°C"),
)

# (figure name prefix, suffix, what it is): the first that matches describes a figure
_MEANING = (
    ("offset_repeatability_", "_mv_per_v", "standard deviation of the flipped offset over 20 readings"),
    ("offset_drift_", "", "bridge offset drift with the board's temperature"),
    ("offset_", "_mv_per_v", "bridge offset (SET + RESET)/2, referred to the bridge through the nominal gain"),
    ("bridge_to_adc_", "", "sensor sensitivity × preamp gain, from the coil sweep, through the nominal gain"),
    ("linearity_error_", "", "largest deviation of the sweep from its straight line, % of the span"),
    ("saturation_onset_", "", "smallest field where the sweep leaves its line by 1 % (none: linear throughout)"),
    ("hysteresis_", "", "largest difference of the sweep up and down, in field"),
    ("sweep_limit_", "", "what ended the sweep: the ADC clipping or the coil current's range"),
    ("delta_s_pct", "", "ΔS/S = S_y/S_x − 1 of the sensor chains, from the coil sweeps (no soft iron: the coils "
                        "are on the die)"),
    ("noise_flipped_", "", "RMS of the flipped signal (SET − RESET)/2, two conversions, detrended"),
    ("noise_density_", "", "one-sided amplitude spectral density of the flipped signal at the stream rate, "
                           "Welch (Hann, 50 % overlap, mean of the segments' periodograms), over the white floor; "
                           "white noise: noise per conversion / √rate"),
    ("noise_welch_segments", "", "segments averaged in the Welch estimate"),
    ("noise_welch_resolution_hz", "", "frequency resolution of the Welch estimate"),
    ("noise_samples", "", "flipped samples in the noise record"),
    ("noise_gaps", "", "gaps in the record (dropped samples): each gap-free run detrended on its own"),
    ("noise_", "_a_per_m", "RMS noise per conversion (one polarity, one ADC conversion): the flipped signal's × √2"),
    ("stream_rate_per_s", "", "flipped samples per second of the noise record"),
    ("flip_residue_before_", "", "offset shift a field beyond the linear range leaves, before a flip"),
    ("flip_residue_after_", "", "the same after a SET/RESET flip: what the flip leaves"),
    ("temperature_span_k", "", "how far the board's temperature moved during the temperature probes"),
    ("sensitivity_tempco_datasheet", "", "the data sheet's figure, for comparison"),
    ("sensitivity_tempco_", "", "open-loop sensitivity tempco (the coil's 0.01 %/K taken off the probe)"),
    ("closed_loop_scale_tempco_", "", "drift of the field measured through the feedback loop, host coil "
                                      "correction applied"),
    ("coil_tempco_datasheet", "", "the data sheet's figure, for comparison"),
    ("coil_tempco_", "", "compensation coil field factor tempco implied by the closed-loop drift"),
    ("beta_incl_soft_iron_deg", "", "non-orthogonality β from a rotation: the sensors' own PLUS the board's soft "
                                    "iron (about 2 W_xy); not separated"),
    ("rotation_delta_s_incl_soft_iron_pct", "", "ΔS/S from a rotation: the sensor chains' PLUS the board's soft "
                                                "iron (W_yy/W_xx)"),
    ("soft_iron_delta_s_pct", "", "the soft iron's share of the rotation's ΔS: the rotation's ratio over the coil "
                                  "sweeps'"),
    ("rotation_temperature_c", "", "mean board temperature during the rotation (its β and ΔS hold there)"),
    ("serial_number", "", "the board's serial number"),
    ("mode", "", "feedback: through the electro-magnetic feedback loop; open_loop: off the bridge"),
)

_DATASHEET = (  # (figure name prefix, suffix, what the data sheet / the note says)
    ("sensitivity_tempco_", "_pct_per_k", "−0.31 %/K typ. (§5.5.7)"),
    ("coil_tempco_", "_pct_per_k", "0.01 %/K typ. for A_comp (§5.5.7)"),
    ("closed_loop_scale_tempco_", "_pct_per_k", "A_comp's 0.01 %/K, which the host corrects: 0 left nominally"),
    ("offset_drift_", "_uv_per_v_per_k", "±3 µV/V/K max. (§5.1)"),
    ("offset_repeatability_", "_mv_per_v", "not stated (flipping cancels the offset, §5.2)"),
    ("offset_", "_mv_per_v", "±1.5 mV/V max. (Table 1)"),
    ("bridge_to_adc_", "_mv_per_v_per_ka_per_m", "16 (mV/V)/(kA/m) typ. sensor sensitivity (Table 1)"),
    ("saturation_onset_", "_a_per_m", "applicable range ±200 A/m (Table 1): linear within it"),
    ("linearity_error_", "_pct", "not stated in AN00022 (linear over ±0.2 kA/m, Table 1)"),
    ("delta_s_pct", "", "not a sensor figure: trimmed or corrected (§5.3); error ≈ 0.3°/% (§10)"),
    ("rotation_delta_s_incl_soft_iron_pct", "", "not a sensor figure: corrected (§5.3); error ≈ 0.3°/% (§10)"),
    ("beta_incl_soft_iron_deg", "", "sensors: ±2° max. (§5.1, §5.4); error ≈ 1°/° (§10)"),
    ("flip_residue_", "_a_per_m", "flip current typ. 1 A through both set/reset coils (§5.5.1)"),
)


def _clean(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def unit_of(name: str) -> str:
    """The unit a figure's name carries (units are in the names), or '' for a count or a word."""
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def meaning_of(name: str) -> str:
    """What a figure is, in words."""
    for prefix, suffix, text in _MEANING:
        if name.startswith(prefix) and name.endswith(suffix):
            return text
    return ""


def datasheet_figure(name: str) -> str:
    """The data sheet's figure for a characterisation figure, as AN00022 quotes it; 'not stated in
    AN00022' for a measured figure the note gives none for; '' for a bookkeeping entry."""
    if "datasheet" in name:
        return ""
    for prefix, suffix, text in _DATASHEET:
        if name.startswith(prefix) and name.endswith(suffix):
            return text
    bookkeeping = ("noise_welch", "stream_rate", "temperature_span", "rotation_temperature")
    if unit_of(name) and not name.startswith(bookkeeping):
        return "not stated in AN00022"
    return ""


def _write_csvs(result: Characterisation, directory: Path, paths: dict[str, Path]) -> None:
    series = dict(result.series)
    for name, data in series.items():
        path = directory / f"{name}.csv"
        head = next((v for k, v in _CSV_HEADERS.items() if name.startswith(k)), "")
        buf = io.StringIO()
        np.savetxt(buf, np.atleast_2d(data), delimiter=",", header=head, comments="")
        write_atomic(path, buf.getvalue())
        paths[name] = path
    if result.temperature_log:
        lines = [_CSV_HEADERS["temperature_log"]] + [f"{t:.3f},{c:.3f},{step}" for t, c, step in result.temperature_log]
        paths["temperature_log"] = directory / "temperature_log.csv"
        write_atomic(paths["temperature_log"], "\n".join(lines) + "\n")


def _sweep_plot(plt, result: Characterisation) -> tuple[str, str] | None:
    sweeps = sorted(k for k in result.series if k.startswith("sweep_"))
    if not sweeps:
        return None
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.5, 6.4), sharex=True, gridspec_kw={"height_ratios": [1, 2]})
    for k in sweeps:
        d = result.series[k]
        axis = k[6:]
        top.plot(d[:, 1], d[:, 2], "o-", ms=2.5, lw=0.8, label=f"{axis} up")
        top.plot(d[:, 1], d[:, 3], "x--", ms=2.5, lw=0.8, label=f"{axis} down")
        ok_up, ok_down = d[:, 6] == 0, d[:, 7] == 0
        bottom.plot(d[ok_up, 1], d[ok_up, 4], "o-", ms=3, lw=0.8, label=f"{axis} up")
        bottom.plot(d[ok_down, 1], d[ok_down, 5], "x--", ms=3, lw=0.8, label=f"{axis} down")
    for ax in (top, bottom):
        ax.grid(True, lw=0.3)
        for edge in (-200.0, 200.0):
            ax.axvline(edge, color="#c00", lw=0.6, ls=":")
    top.set_ylabel("flipped signal (ADC codes)")
    top.set_title("coil sweeps: the signal, and its residual from the straight line")
    top.legend(fontsize=7, ncol=2)
    bottom.axhline(0, color="#888", lw=0.6)
    bottom.set_xlabel("coil field (A/m) = current × the board's coil field factor; dotted: ±200 A/m applicable range")
    bottom.set_ylabel("residual from linear (A/m)")
    bottom.legend(fontsize=7, ncol=2, title="up − down: hysteresis; curvature: non-linearity", title_fontsize=7)
    fig.tight_layout()
    try:
        return "Coil sweeps: residual from linear (linearity and hysteresis)", _png_data(fig)
    finally:
        plt.close(fig)


def _noise_plots(plt, result: Characterisation) -> list[tuple[str, str]]:
    out = []
    f = result.figures
    for kind, title, xl, yl in (
            ("spectrum", "Noise spectral density of the flipped signal (Welch)", "frequency (Hz)",
             "one-sided amplitude density (A/m/√Hz)"),
            ("allan", "Allan deviation of the flipped signal", "averaging time τ (s)", "Allan deviation (A/m)")):
        keys = sorted(k for k in result.series if k.startswith(kind + "_"))
        if not keys:
            continue
        fig, ax = plt.subplots(figsize=(7, 4))
        for k in keys:
            d = result.series[k]
            axis = k.split("_", 1)[1]
            line, = ax.loglog(d[:, 0], d[:, 1], "-" if kind == "spectrum" else "o-", lw=0.8, label=axis)
            density = f.get(f"noise_density_{axis}_a_per_m_per_rthz")
            if kind == "spectrum" and density:
                ax.axhline(density, color=line.get_color(), ls="--", lw=0.7,
                           label=f"{axis} white floor {density:.3g} A/m/√Hz")
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(title)
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        out.append((title, _png_data(fig)))
        plt.close(fig)
    return out


def _temperature_plot(plt, result: Characterisation) -> tuple[str, str] | None:
    log = result.temperature_log
    if len(log) < 2 or np.ptp([c for _, c, _ in log]) < TEMPERATURE_PLOT_MIN_SPAN_K:
        return None
    t = np.array([x[0] for x in log])
    c = np.array([x[1] for x in log])
    fig, ax = plt.subplots(figsize=(7, 3.4))
    ax.plot(t, c, ".-", lw=0.8)
    seen = set()
    for ti, _, step in log:
        if step not in seen and step != "end":
            seen.add(step)
            ax.axvline(ti, color="#bbb", lw=0.6)
            ax.text(ti, 0.98, f" {step}", transform=ax.get_xaxis_transform(), fontsize=7, rotation=90, va="top")
    ax.set_xlabel("time since the start (s)")
    ax.set_ylabel("board temperature (°C)")
    ax.set_title("temperature during the run")
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    try:
        return "Temperature during the run", _png_data(fig)
    finally:
        plt.close(fig)


def _rotation_plot(plt, result: Characterisation) -> tuple[str, str] | None:
    if "rotation" not in result.series:
        return None
    d = result.series["rotation"]
    hx, hy = d[:, 3], d[:, 4]
    cx, cy = float(np.mean(hx)), float(np.mean(hy))
    radius = float(np.mean(np.hypot(hx - cx, hy - cy)))
    fig, ax = plt.subplots(figsize=(5.4, 5.4))
    ax.plot(hx, hy, ".", ms=5, label="measured")
    t = np.linspace(0, 2 * np.pi, 361)
    ax.plot(cx + radius * np.cos(t), cy + radius * np.sin(t), "-", lw=0.7, color="#888",
            label=f"circle r = {radius:.2f} A/m about the centre")
    ax.plot([cx], [cy], "x", color="#c00", label=f"centre ({cx:.2f}, {cy:.2f}) A/m")
    ax.plot([0], [0], "+", color="k", ms=10, label="origin")
    ax.axhline(0, color="#bbb", lw=0.5)
    ax.axvline(0, color="#bbb", lw=0.5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.set_title("Lissajous (rotation), field through the nominal chain")
    ax.set_xlabel("Hx (A/m)")
    ax.set_ylabel("Hy (A/m)")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    try:
        return "Lissajous test diagram", _png_data(fig)
    finally:
        plt.close(fig)


def write_characterisation(result: Characterisation, directory: Path) -> dict[str, Path]:
    from bench.reports.plots import _pyplot
    plt = _pyplot()
    make_dir(directory, "--out")
    paths: dict[str, Path] = {}
    figures = _clean(result.figures)
    paths["json"] = directory / "figures.json"
    write_atomic(paths["json"], json.dumps({**figures, "traceability": result.trace}, indent=1) + "\n")
    _write_csvs(result, directory, paths)
    images = [p for p in (_sweep_plot(plt, result),) if p]
    images += _noise_plots(plt, result)
    images += [p for p in (_temperature_plot(plt, result), _rotation_plot(plt, result)) if p]
    paths["html"] = directory / "report.html"
    write_atomic(paths["html"], _page(result, figures, images))
    return paths


def _trace_table(trace: dict) -> str:
    labels = (("date_utc", "date (UTC), started"), ("finished_utc", "finished (UTC)"), ("station", "station"),
              ("operator", "operator"), ("port", "port"), ("board_serial", "board serial"),
              ("firmware_version", "firmware version"), ("protocol_version", "protocol version"),
              ("software_version", "software version"), ("stage", "stage"), ("limits_version", "limits version"))
    rows = "".join(f"<tr><th class='l'>{html.escape(label)}</th><td class='l'>{html.escape(str(trace.get(k, '-')))}"
                   f"</td></tr>" for k, label in labels)
    return f"<table class='trace'>{rows}</table>"


def _temperature_note(result: Characterisation) -> str:
    log = result.temperature_log
    if not log:
        return "<p>The board has no temperature sensor: the temperature during the run is not known.</p>"
    temps = [c for _, c, _ in log]
    span = max(temps) - min(temps)
    if span < TEMPERATURE_PLOT_MIN_SPAN_K:
        return (f"<p>Temperature steady during the run: {min(temps):.2f} °C (moved {span:.3f} K over "
                f"{len(log)} readings; plotted when it moves {TEMPERATURE_PLOT_MIN_SPAN_K} K or more).</p>")
    return f"<p>Temperature moved {span:.2f} K during the run, {min(temps):.2f} to {max(temps):.2f} °C.</p>"


def _page(result: Characterisation, figures: dict, images: list[tuple[str, str]]) -> str:
    rows = "".join(f"<tr><td class='l'>{html.escape(k)}</td><td>{html.escape(_fmt(v))}</td>"
                   f"<td class='l'>{html.escape(unit_of(k))}</td><td class='l'>{html.escape(meaning_of(k))}</td>"
                   f"<td class='l'>{html.escape(datasheet_figure(k))}</td></tr>"
                   for k, v in figures.items() if k != "budget")
    budget = figures.get("budget") or {}
    inputs = budget.get("inputs", {})
    term_input = {"offset": "offset_pct", "sensitivity": "ds_pct", "nonorthogonality": "beta_deg",
                  "quantisation": "quantisation"}
    brows = "".join(
        f"<tr><td class='l'>{html.escape(k)}</td><td>{v:.3f}</td>"
        f"<td class='l'>{html.escape(_input_text(inputs.get(term_input.get(k, ''), {})))}</td></tr>"
        for k, v in budget.get("terms", {}).items())
    missing = "".join(f"<p>{html.escape(k)}: {html.escape(i['source'])}</p>" for k, i in inputs.items()
                      if i.get("value") is None)
    pics = "".join(f"<h2>{html.escape(t)}</h2><img alt='{html.escape(t)}' src='data:image/png;base64,{b}'>"
                   for t, b in images)
    serial = html.escape(str(figures.get("serial_number")))
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>characterisation {serial}</title>
<style>{STYLE}</style></head><body><h1>Characterisation of {serial}</h1>
{_trace_table(result.trace)}
<p>Noise figures: <b>noise_&lt;axis&gt;_a_per_m</b> is per conversion (one polarity, one ADC conversion);
the density, the Allan deviation and <b>noise_flipped_&lt;axis&gt;_a_per_m</b> are of the flipped signal
(SET − RESET)/2 at the stream rate (the Allan deviation not detrended: a drift shows at long τ).
β and ΔS from a rotation include the board's soft iron (a rotation cannot
separate it); delta_s_pct from the coil sweeps does not.</p>
{_temperature_note(result)}
<h2>Figures</h2><table><tr><th>figure</th><th>value</th><th>unit</th><th>what it is</th>
<th>KMZ52 data sheet (as AN00022 quotes it)</th></tr>{rows}</table>
<h2>Predicted error budget (AN00022 §10, uncorrected board)</h2>
<table><tr><th>term</th><th>max. error (°)</th><th>from</th></tr>{brows}
<tr><td class='l'><b>total (eq. 16)</b></td><td>{budget.get('total_deg', 0):.3f}</td><td></td></tr></table>
{missing}{pics}</body></html>
"""


def _input_text(entry: dict) -> str:
    if not entry:
        return ""
    value = entry.get("value")
    return f"{entry.get('source', '')}: {value:.4g}" if isinstance(value, float) else str(entry.get("source", ""))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "-" if v is None else str(v)
