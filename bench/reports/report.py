"""Reports: per board an HTML page (Lissajous, heading error against angle, every figure) and its
JSON record; per station a summary page. Pictures are embedded, so one file travels alone."""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.common.output import make_dir, write_atomic
from bench.station.measurements import FIELD_STRENGTH, VERIFY_MAX_ERROR
from bench.station.results import CPK_MIN_N
from bench.station.station import BoardOutcome

STYLE = """body{font-family:sans-serif;margin:2em;max-width:70em}table{border-collapse:collapse}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#eee}td.l{text-align:left}
.PASS{background:#d8f5d8}.MARGINAL{background:#fff3c4}.FAIL{background:#f8d0d0}
.ERROR,.ABORTED{background:#e4e4e4}
h1 span{padding:0 .4em}table.trace th{text-align:left;background:#f6f6f6}"""


def _png_data(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return base64.b64encode(buf.getvalue()).decode()


def _lissajous(plt, outcome: BoardOutcome) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.8))
    for ax, data, name in zip(axes, (outcome.raw, outcome.corrected), ("raw", "corrected")):
        if data is None:
            ax.set_axis_off()
            ax.text(0.5, 0.5, "no calibration: nothing corrected", ha="center", va="center", transform=ax.transAxes)
            continue
        ax.plot(data[:, 0], data[:, 1], ".", ms=4, label="readings")
        if outcome.field_strength:
            t = np.linspace(0, 2 * np.pi, 361)
            ax.plot(outcome.field_strength * np.cos(t), outcome.field_strength * np.sin(t), lw=0.8, color="gray",
                    label=f"ideal circle, r = {outcome.field_strength:.2f} A/m")
        centre = data[:, :2].mean(axis=0)
        ax.plot([centre[0]], [centre[1]], "x", color="#c00", ms=8,
                label=f"centre ({centre[0]:.2f}, {centre[1]:.2f})")
        ax.plot([0], [0], "+", color="k", ms=12, mew=1.2, label="origin")
        ax.axhline(0, color="#bbb", lw=0.5)
        ax.axvline(0, color="#bbb", lw=0.5)
        ax.grid(True, lw=0.3)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"Lissajous, {name}")
        ax.set_xlabel("Vx (A/m)")
        ax.set_ylabel("Vy (A/m)")
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    try:
        return _png_data(fig)
    finally:
        plt.close(fig)


def heading_error_figure(plt, outcome: BoardOutcome):
    """Heading error against the reference angle, the verify_max_error_deg limit at ± its USL,
    ticks every 45°."""
    run = outcome.run
    limit = next((m for m in run.measurements if m.name == VERIFY_MAX_ERROR.name), None)
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    angles, errors = zip(*outcome.verify)
    ax.plot(angles, errors, "o-", label="heading error")
    ax.axhline(0, color="#888", lw=0.6)
    if limit is not None and limit.high is not None:
        for sign in (1, -1):
            ax.axhline(sign * limit.high, color="#c00", ls="--", lw=0.9,
                       label=f"limit ±{limit.high:g}° ({VERIFY_MAX_ERROR.name})" if sign > 0 else None)
        reach = max(limit.high, max(abs(e) for e in errors))
        ax.set_ylim(-1.25 * reach, 1.25 * reach)
    ax.set_xticks(np.arange(0, 361, 45))
    ax.set_xlim(-5, 365)
    ax.set_xlabel("reference angle (deg)")
    ax.set_ylabel("heading error (deg)")
    ax.set_title("verification with the stored calibration")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return fig


def _heading_error(plt, outcome: BoardOutcome) -> str:
    fig = heading_error_figure(plt, outcome)
    try:
        return _png_data(fig)
    finally:
        plt.close(fig)


def _figures(outcome: BoardOutcome) -> list[tuple[str, str]]:
    from bench.reports.plots import _pyplot
    plt = _pyplot()
    out = []
    if outcome.raw is not None:
        out.append(("Lissajous test diagram (AN00022 Figure 20)", _lissajous(plt, outcome)))
    if outcome.verify:
        out.append(("Heading error against angle", _heading_error(plt, outcome)))
    return out


def calibration_section(run) -> str:
    """What the run wrote into the board and what the board holds now, in words (never a bare {})."""
    from bench.station.outcome import CalibrationState
    record = html.escape(json.dumps(run.calibration, indent=1)) if run.calibration else ""
    state = run.calibration_state
    if state is CalibrationState.NEW:
        text = "Written into the board and read back identical: the board now holds this calibration."
    elif state is CalibrationState.RESTORED:
        text = ("This run wrote a calibration, then put the board's earlier record back (the run did not pass): "
                "the record below is not in force.")
    elif state is CalibrationState.OLD:
        text = "Nothing written: the board keeps the calibration it had before the run."
    elif state is CalibrationState.NONE:
        text = "No calibration on the board: it had none and none was written (or this run's was erased again)."
    else:
        text = ("Unknown: the link failed during the write and the board could not be asked what it holds; "
                "read it with `compass-bench cal` before using the board.")
    if not record and state is not CalibrationState.NEW:
        record_html = ""
    else:
        record_html = f"<pre>{record or '(no record kept)'}</pre>"
    fit = ""
    if run.fit and state is not CalibrationState.NEW:
        fit = ("<p>The fit this run computed (not in force on the board):</p>"
               f"<pre>{html.escape(json.dumps(run.fit, indent=1))}</pre>")
    return f"<h2>Calibration</h2><p><b>{html.escape(state.value)}</b>: {html.escape(text)}</p>{record_html}{fit}"


def _trace_rows(run) -> str:
    items = (("date (UTC)", f"{run.started_utc} to {run.finished_utc}"), ("station", run.station_id),
             ("fixture", run.fixture), ("operator", run.operator or "-"), ("port", run.port),
             ("board serial", run.board_serial), ("firmware version", run.firmware_version),
             ("software version", f"compass-bench {run.software_version}"), ("limits version", run.limits_version),
             ("run", run.run_uuid))
    return "".join(f"<tr><th class='l'>{html.escape(k)}</th><td class='l'>{html.escape(str(v))}</td></tr>"
                   for k, v in items)


def _limit(v: float | None) -> str:
    return "" if v is None else f"{v:g}"


def report_stem(board_serial: str, run_uuid: str) -> str:
    """The name a run's report files share: BOARD-UUID8."""
    return f"{board_serial or 'unknown'}-{run_uuid[:8]}"


def mark_reports_aborted(directory: Path, closed: list[dict[str, Any]]) -> list[Path]:
    """``mark_report_aborted`` for each dead run ``reconcile`` closed (its rows, each with its ``note``)."""
    return [path for row in closed for path in mark_report_aborted(
        directory, row["board_serial"], row["run_uuid"],
        "the run's process ended after this report was written and before the run was recorded (killed?); the "
        f"next start at the fixture recorded it as ABORTED: {row['note']}")]


def mark_report_aborted(directory: Path, board_serial: str, run_uuid: str, note: str) -> list[Path]:
    """A dead run's report, written before its record (``board_report`` comes first) by a process killed before
    the record, rewritten to say what the database now says: ABORTED, with ``note``; returns the files changed.

    The figures and measurements stay (what the run saw), under a heading that no longer gives its verdict."""
    stem = report_stem(board_serial, run_uuid)
    changed = []
    json_path, html_path = directory / f"{stem}.json", directory / f"{stem}.html"
    if json_path.is_file():
        data = json.loads(json_path.read_text(encoding="utf-8"))
        if data.get("run_uuid") == run_uuid and data.get("verdict") != "ABORTED":
            data["verdict_when_written"], data["verdict"] = data.get("verdict"), "ABORTED"
            data["error"] = "; ".join(e for e in (data.get("error"), note) if e)
            write_atomic(json_path, json.dumps(data, indent=1) + "\n")
            changed.append(json_path)
    if html_path.is_file():
        page = html_path.read_text(encoding="utf-8")
        head = page.find("<h1>")
        end = page.find("</h1>", head)
        if head >= 0 and end > head and "class=\"ABORTED\"" not in page[head:end]:
            banner = (f"<h1><span class=\"ABORTED\">ABORTED</span> board {html.escape(board_serial)}</h1>"
                      f"<p><b>Not recorded as written:</b> {html.escape(note)}</p>")
            write_atomic(html_path, page[:head] + banner + page[end + len("</h1>"):])
            changed.append(html_path)
    return changed


def board_report(outcome: BoardOutcome, directory: Path) -> tuple[Path, Path]:
    """Write BOARD-UUID.html and .json into ``directory``; returns both paths."""
    make_dir(directory, "--out")
    run = outcome.run
    stem = report_stem(run.board_serial, run.run_uuid)
    data = run.as_dict()
    json_path = directory / f"{stem}.json"
    write_atomic(json_path, json.dumps(data, indent=1) + "\n")
    rows = "".join(
        f"<tr class='{m.verdict.value}'><td class='l'>{html.escape(m.name)}</td><td>{m.value:.5g}</td>"
        f"<td class='l'>{html.escape(m.unit)}</td><td>{_limit(m.low)}</td><td>{_limit(m.high)}</td>"
        f"<td class='l'>{m.verdict.value}</td></tr>"
        for m in run.measurements)
    pictures = "".join(f"<h2>{html.escape(title)}</h2>"
                       f"<img alt='{html.escape(title)}' src='data:image/png;base64,{b64}'>"
                       for title, b64 in _figures(outcome))
    failed = (f"<p><b>Failed:</b> {html.escape(', '.join(run.failed_limits))}</p>" if run.failed_limits else "")
    error = f"<p><b>Error:</b> {html.escape(run.error)}</p>" if run.error else ""
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(stem)}</title>
<style>{STYLE}</style></head><body>
<h1><span class="{run.verdict.value}">{run.verdict.value}</span> board {html.escape(run.board_serial)}</h1>
<table class="trace">{_trace_rows(run)}</table>
{failed}{error}
<h2>Measurements</h2><table><tr><th>measurement</th><th>value</th><th>unit</th><th>LSL</th><th>USL</th>
<th>verdict</th></tr>{rows}</table>
{pictures}
{calibration_section(run)}
</body></html>
"""
    html_path = directory / f"{stem}.html"
    write_atomic(html_path, page)
    return html_path, json_path


def _spc_figure(plt, name: str, p: dict) -> str:
    """Histogram and individuals control chart (I chart: centre line, +/-3 sigma from the mean moving
    range / 1.128) of one measurement, with its LSL and USL."""
    values = np.asarray(p["values"], dtype=float)
    fig, (hist, chart) = plt.subplots(1, 2, figsize=(10, 3.0), gridspec_kw={"width_ratios": [1, 1.6]})
    hist.hist(values, bins=min(20, max(5, len(values) // 2)), color="#1f5fa8", alpha=0.8)
    chart.plot(np.arange(1, len(values) + 1), values, "o-", ms=3, lw=0.8, color="#1f5fa8")
    chart.axhline(p["mean"], color="#1a7f37", lw=0.8, label="mean")
    if len(values) > 1:
        sigma = float(np.mean(np.abs(np.diff(values)))) / 1.128
        for sign in (1, -1):
            chart.axhline(p["mean"] + sign * 3 * sigma, color="#1a7f37", ls=":", lw=0.8,
                          label="±3σ control limits (moving range)" if sign > 0 else None)
    for value, label in ((p["low"], "LSL"), (p["high"], "USL")):
        if value is not None:
            hist.axvline(value, color="#c00", ls="--", lw=0.9)
            chart.axhline(value, color="#c00", ls="--", lw=0.9, label=f"{label} {value:g}")
    unit = f" ({p['unit']})" if p.get("unit") else ""
    hist.set_xlabel(f"{name}{unit}")
    hist.set_ylabel("boards")
    hist.set_title("histogram; dashed: LSL/USL", fontsize=9)
    chart.set_xlabel("judged run, in order")
    chart.set_ylabel(f"{name}{unit}", fontsize=8)
    chart.set_title("control chart (individuals)", fontsize=9)
    chart.legend(fontsize=6, loc="best")
    for ax in (hist, chart):
        ax.grid(True, lw=0.3)
    fig.tight_layout()
    try:
        return _png_data(fig)
    finally:
        plt.close(fig)


def cpk_text(p: dict) -> str:
    """Cpk with its sample size and interval, flagged when n is too small to lean on."""
    if p["cpk"] is None:
        return "-"
    low_high = p.get("cpk_interval")
    interval = f", 95 % CI {low_high[0]:.2f} to {low_high[1]:.2f}" if low_high else ""
    warn = f"; n &lt; {CPK_MIN_N}: indicative only" if p.get("cpk_small_n", p["n"] < CPK_MIN_N) else ""
    return f"{p['cpk']:.2f} (n = {p['n']}{interval}){warn}"


def _station_trace(runs: list[dict], source: str) -> str:
    from bench import __version__
    stations = sorted({r["station_id"] for r in runs}) or ["-"]
    operators = sorted({r["operator"] for r in runs if r["operator"]}) or ["-"]
    limits = sorted({r["limits_version"] for r in runs}) or ["-"]
    software = sorted({r["software_version"] for r in runs}) or ["-"]
    firmware = sorted({r["firmware_version"] for r in runs}) or ["-"]
    span = f"{runs[0]['started_utc']} to {runs[-1]['finished_utc']}" if runs else "-"
    items = (("generated (UTC)", _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")),
             ("runs from", span), ("station", ", ".join(stations)), ("operator", ", ".join(operators)),
             ("limits version", ", ".join(limits)), ("firmware versions", ", ".join(firmware)),
             ("software versions of the runs", ", ".join(software)),
             ("report by", f"compass-bench {__version__}"), ("source", source or "-"))
    return "".join(f"<tr><th class='l'>{html.escape(k)}</th><td class='l'>{html.escape(v)}</td></tr>"
                   for k, v in items)


def station_report(summary: dict, runs: list[dict], path: Path, title: str = "Station summary", *,
                   source: str = "", progress: Callable[[int, int, str], None] | None = None) -> Path:
    """The station's summary page: traceability, yield with the MARGINAL count, the failed limits, every
    measurement's distribution (n, mean, std, min, max, LSL, USL, MARGINAL and FAIL counts, Cpk with
    its n and interval), its histogram and control chart, and the boards. ``progress(done, total, name)``
    is told of each measurement's chart as it is drawn (the slow part: a second or more each on a busy machine)."""
    from bench.reports.plots import _pyplot
    rows = "".join(
        f"<tr class='{r['verdict']}'><td>{r['id']}</td><td class='l'>{html.escape(r['board_serial'])}</td>"
        f"<td class='l'>{html.escape(r['fixture'])}</td><td class='l'>{html.escape(r['finished_utc'])}</td>"
        f"<td class='l'>{r['verdict']}</td><td class='l'>{html.escape(', '.join(r['failed_limits']))}</td></tr>"
        for r in runs)
    parameters = summary["parameters"]
    params = "".join(
        f"<tr><td class='l'>{html.escape(name)}</td><td class='l'>{html.escape(p.get('unit', ''))}</td>"
        f"<td>{p['n']}</td><td>{p['mean']:.5g}</td><td>{p['std']:.3g}</td><td>{p['min']:.5g}</td>"
        f"<td>{p['max']:.5g}</td><td>{_limit(p['low'])}</td><td>{_limit(p['high'])}</td>"
        f"<td>{p.get('marginal', 0)}</td><td>{p.get('failed', 0)}</td><td class='l'>{cpk_text(p)}</td></tr>"
        for name, p in parameters.items())
    failures = sorted(summary.get("failures_by_limit", {}).items(), key=lambda kv: -kv[1])
    pareto = "".join(f"<tr><td class='l'>{html.escape(k)}</td><td>{v}</td></tr>" for k, v in failures)
    plt = _pyplot() if parameters else None
    charted = [(name, p) for name, p in parameters.items() if p.get("values")]
    figures = []
    for k, (name, p) in enumerate(charted):
        if progress:
            progress(k, len(charted), name)
        figures.append(f"<h3>{html.escape(name)}</h3><img alt='{html.escape(name)}' src='data:image/png;base64,"
                       f"{_spc_figure(plt, name, p)}'>")
    if progress:
        progress(len(charted), len(charted), "")
    charts = "".join(figures)
    y, by = summary["yield"], summary.get("by_verdict", {})
    marginal = by.get("MARGINAL", 0)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>{STYLE}</style></head><body><h1>{html.escape(title)}</h1>
<table class="trace">{_station_trace(runs, source)}</table>
<p>{summary['runs']} runs: {by.get('PASS', 0)} PASS, {marginal} MARGINAL (passed, near a limit),
{summary['failed']} FAIL, {summary.get('errors', 0)} ERROR, {summary.get('aborted', 0)} ABORTED.
Yield {'-' if y is None else f'{y:.1%}'} of {summary.get('judged', 0)} judged
(PASS and MARGINAL count as passed; ERROR and ABORTED are not judged).</p>
<h2>Key parameters</h2>
<p>Cpk = min(USL − mean, mean − LSL) / 3σ over the judged runs, shown with its sample size n and an approximate
95 % interval (Bissell); below n = {CPK_MIN_N} it is marked indicative only: at n = 30 and Cpk 1.33 the
interval still spans ±0.36.</p>
<table><tr><th>measurement</th><th>unit</th><th>n</th><th>mean</th><th>std</th><th>min</th><th>max</th>
<th>LSL</th><th>USL</th><th>MARGINAL</th><th>FAIL</th><th>Cpk</th></tr>{params}</table>
<h2>Failed limits</h2>
{"<table><tr><th>limit</th><th>runs failed</th></tr>" + pareto + "</table>" if pareto else "<p>None.</p>"}
<h2>Boards</h2><table><tr><th>run</th><th>serial</th><th>fixture</th><th>finished</th><th>verdict</th>
<th>failed limits</th></tr>{rows}</table>
<h2>Histograms and control charts</h2>{charts or "<p>No measurements yet.</p>"}</body></html>
"""
    write_atomic(path, page)
    return path


def outcome_from_row(row: dict, capture_csv: str = "") -> BoardOutcome:
    """A run as the database holds it, rebuilt for :func:`board_report` (a report lost to a crash
    is regenerated from the database, the source of truth): the raw Lissajous from the stored
    capture, the verification points, every measurement."""
    from bench.station.outcome import CalibrationState, Judgement, Verdict
    from bench.station.results import MeasurementRow, RunRecord
    rows = [MeasurementRow(name, float("nan") if m["value"] is None else float(m["value"]), m["unit"], m["low"],
                           m["high"], Judgement(m["verdict"])) for name, m in row["measurements"].items()]
    state = row.get("calibration_state") or CalibrationState.UNKNOWN.value
    run = RunRecord(row["board_serial"], row["firmware_version"], row["software_version"], row["station_id"],
                    row["operator"], row["fixture"], row["port"], row["started_utc"], row["finished_utc"],
                    row["limits_version"], Verdict(row["verdict"]), rows, list(row["failed_limits"]), row["error"],
                    row["fit"], row["calibration"], capture_csv, row["run_uuid"], row.get("failed_step", ""),
                    CalibrationState(state), [(p["angle_deg"], p["error_deg"]) for p in row.get("verify", [])])
    outcome = BoardOutcome(run, verify=list(run.verify))
    lines = [line for line in capture_csv.splitlines() if line and not line.startswith("#")]
    if len(lines) > 1:
        header = lines[0].split(",")
        if "x" in header and "y" in header:
            ix, iy = header.index("x"), header.index("y")
            outcome.raw = np.array([[float(c.split(",")[ix]), float(c.split(",")[iy])] for c in lines[1:]])
    _rebuild_correction(outcome, row)
    return outcome


def _rebuild_correction(outcome: BoardOutcome, row: dict) -> None:
    """The corrected Lissajous and the ideal circle from the stored calibration (offset, matrix,
    rotation, field strength), as the run drew them; nothing when the run stored none."""
    cal = row.get("calibration") or {}
    strength = cal.get("field_strength") or (row["measurements"].get(FIELD_STRENGTH.name) or {}).get("value")
    outcome.field_strength = float(strength) if strength else None
    if outcome.raw is None or not all(k in cal for k in ("offset", "matrix", "rotation")):
        return
    try:
        offset = np.asarray(cal["offset"], dtype=float)[:2]
        matrix = np.asarray(cal["matrix"], dtype=float)[:2, :2]
        rotation = np.asarray(cal["rotation"], dtype=float)[:2, :2]
    except (TypeError, ValueError, IndexError):
        return  # a record of another shape: the raw diagram only
    outcome.corrected = (outcome.raw - offset) @ matrix.T @ rotation.T
