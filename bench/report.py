"""Reports: per board an HTML page (Lissajous, heading error against angle, every figure) and its
JSON record; per station a summary page. Pictures are embedded, so one file travels alone."""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

from .output import make_dir, write_atomic
from .station import BoardOutcome

STYLE = """body{font-family:sans-serif;margin:2em;max-width:70em}table{border-collapse:collapse}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#eee}td.l{text-align:left}
.PASS{background:#d8f5d8}.MARGINAL{background:#fff3c4}.FAIL{background:#f8d0d0}
h1 span{padding:0 .4em}"""


def _png_data(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return base64.b64encode(buf.getvalue()).decode()


def _figures(outcome: BoardOutcome) -> list[tuple[str, str]]:
    from .plots import _pyplot
    plt = _pyplot()
    out = []
    if outcome.raw is not None:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.6))
        for ax, data, name in zip(axes, (outcome.raw, outcome.corrected), ("raw", "corrected")):
            if data is None:
                continue
            ax.plot(data[:, 0], data[:, 1], ".", ms=4)
            if name == "corrected" and outcome.field_strength:
                t = np.linspace(0, 2 * np.pi, 361)
                ax.plot(outcome.field_strength * np.cos(t), outcome.field_strength * np.sin(t), lw=0.7, color="gray")
            ax.axhline(0, color="#bbb", lw=0.5)
            ax.axvline(0, color="#bbb", lw=0.5)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"Lissajous, {name}")
            ax.set_xlabel("Vx (A/m)")
            ax.set_ylabel("Vy (A/m)")
        fig.tight_layout()
        out.append(("Lissajous test diagram (AN00022 Figure 20)", _png_data(fig)))
        plt.close(fig)
    if outcome.verify:
        fig, ax = plt.subplots(figsize=(7, 3.6))
        angles, errors = zip(*outcome.verify)
        ax.plot(angles, errors, "o-")
        ax.axhline(0, color="#888", lw=0.6)
        ax.set_xlabel("reference angle (deg)")
        ax.set_ylabel("heading error (deg)")
        ax.set_title("verification with the stored calibration")
        ax.grid(True, lw=0.3)
        fig.tight_layout()
        out.append(("Heading error against angle", _png_data(fig)))
        plt.close(fig)
    return out


def board_report(outcome: BoardOutcome, directory: Path) -> tuple[Path, Path]:
    """Write BOARD-UUID.html and .json into ``directory``; returns both paths."""
    make_dir(directory, "--out")
    run = outcome.run
    stem = f"{run.board_serial or 'unknown'}-{run.run_uuid[:8]}"
    data = run.as_dict()
    json_path = directory / f"{stem}.json"
    write_atomic(json_path, json.dumps(data, indent=1) + "\n")
    rows = "".join(
        f"<tr class='{m.verdict.value}'><td class='l'>{html.escape(m.name)}</td><td>{m.value:.5g}</td>"
        f"<td class='l'>{html.escape(m.unit)}</td><td>{'' if m.low is None else f'{m.low:g}'}</td>"
        f"<td>{'' if m.high is None else f'{m.high:g}'}</td><td class='l'>{m.verdict.value}</td></tr>"
        for m in run.measurements)
    pictures = "".join(f"<h2>{html.escape(title)}</h2>"
                       f"<img alt='{html.escape(title)}' src='data:image/png;base64,{b64}'>"
                       for title, b64 in _figures(outcome))
    failed = (f"<p><b>Failed:</b> {html.escape(', '.join(run.failed_limits))}</p>" if run.failed_limits else "")
    error = f"<p><b>Error:</b> {html.escape(run.error)}</p>" if run.error else ""
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(stem)}</title>
<style>{STYLE}</style></head><body>
<h1><span class="{run.verdict.value}">{run.verdict.value}</span> board {html.escape(run.board_serial)}</h1>
<p>firmware {html.escape(run.firmware_version)}, compass-bench {html.escape(run.software_version)}, station
{html.escape(run.station_id)}, fixture {html.escape(run.fixture)}, operator {html.escape(run.operator or '-')},
limits {html.escape(run.limits_version)}; {html.escape(run.started_utc)} to {html.escape(run.finished_utc)}</p>
{failed}{error}
<h2>Measurements</h2><table><tr><th>measurement</th><th>value</th><th>unit</th><th>low</th><th>high</th>
<th>verdict</th></tr>{rows}</table>
{pictures}
<h2>Calibration written</h2><pre>{html.escape(json.dumps(run.calibration, indent=1))}</pre>
</body></html>
"""
    html_path = directory / f"{stem}.html"
    write_atomic(html_path, page)
    return html_path, json_path


def station_report(summary: dict, runs: list[dict], path: Path, title: str = "Station summary") -> Path:
    rows = "".join(
        f"<tr class='{r['verdict']}'><td>{r['id']}</td><td class='l'>{html.escape(r['board_serial'])}</td>"
        f"<td class='l'>{html.escape(r['fixture'])}</td><td class='l'>{html.escape(r['finished_utc'])}</td>"
        f"<td class='l'>{r['verdict']}</td><td class='l'>{html.escape(', '.join(r['failed_limits']))}</td></tr>"
        for r in runs)
    params = "".join(
        f"<tr><td class='l'>{html.escape(name)}</td><td>{p['n']}</td><td>{p['mean']:.5g}</td><td>{p['std']:.3g}</td>"
        f"<td>{p['min']:.5g}</td><td>{p['max']:.5g}</td><td>{_cpk(p)}</td></tr>"
        for name, p in summary["parameters"].items())
    y = summary["yield"]
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>{STYLE}</style></head><body><h1>{html.escape(title)}</h1>
<p>{summary['runs']} boards, {summary['passed']} passed, {summary['failed']} failed: yield
{'-' if y is None else f'{y:.1%}'}</p>
<h2>Key parameters</h2><table><tr><th>measurement</th><th>n</th><th>mean</th><th>std</th><th>min</th><th>max</th>
<th>Cpk</th></tr>{params}</table>
<h2>Boards</h2><table><tr><th>run</th><th>serial</th><th>fixture</th><th>finished</th><th>verdict</th>
<th>failed limits</th></tr>{rows}</table></body></html>
"""
    write_atomic(path, page)
    return path


def _cpk(p: dict) -> str:
    return "" if p["cpk"] is None else f"{p['cpk']:.2f}"


def outcome_from_row(row: dict, capture_csv: str = "") -> BoardOutcome:
    """A run as the database holds it, rebuilt for :func:`board_report` (a report lost to a crash
    is regenerated from the database, the source of truth): the raw Lissajous from the stored
    capture, the verification points, every measurement."""
    from .outcome import CalibrationState, Judgement, Verdict
    from .results import MeasurementRow, RunRecord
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
    return outcome
