"""The characterisation's files: report.html (every plot embedded), figures.json, and the raw CSVs."""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

import numpy as np

from .characterise import Characterisation
from .output import make_dir, write_atomic
from .report import STYLE, _png_data

PLOTS = ("sweep", "spectrum", "allan", "rotation")


def _clean(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def write_characterisation(result: Characterisation, directory: Path) -> dict[str, Path]:
    from .plots import _pyplot
    plt = _pyplot()
    make_dir(directory, "--out")
    paths: dict[str, Path] = {}
    figures = _clean(result.figures)
    paths["json"] = directory / "figures.json"
    write_atomic(paths["json"], json.dumps(figures, indent=1) + "\n")
    for name, data in result.series.items():
        path = directory / f"{name}.csv"
        header = {"sweep": "current_ma,signal_up_code,signal_down_code",
                  "spectrum": "frequency_hz,density_a_per_m_per_rthz",
                  "allan": "tau_s,allan_deviation_a_per_m", "rotation": "heading_deg,vx_code,vy_code"}
        head = next((v for k, v in header.items() if name.startswith(k)), "")
        import io
        buf = io.StringIO()
        np.savetxt(buf, np.atleast_2d(data), delimiter=",", header=head, comments="")
        write_atomic(path, buf.getvalue())
        paths[name] = path
    images = []
    sweeps = sorted(k for k in result.series if k.startswith("sweep_"))
    if sweeps:
        fig, ax = plt.subplots(figsize=(7, 4))
        for k in sweeps:
            d = result.series[k]
            ax.plot(d[:, 0], d[:, 1], "o-", ms=3, label=f"{k[6:]} up")
            ax.plot(d[:, 0], d[:, 2], "x--", ms=3, label=f"{k[6:]} down")
        ax.set_xlabel("compensation current (mA)")
        ax.set_ylabel("flipped signal (ADC codes)")
        ax.set_title("coil sweeps: sensitivity, linearity, hysteresis")
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        images.append(("Sweep curves", _png_data(fig)))
        plt.close(fig)
    for kind, title, xl, yl in (("spectrum", "Noise spectral density", "frequency (Hz)", "A/m/sqrt(Hz)"),
                                ("allan", "Allan deviation", "averaging time (s)", "A/m")):
        keys = sorted(k for k in result.series if k.startswith(kind + "_"))
        if not keys:
            continue
        fig, ax = plt.subplots(figsize=(7, 4))
        for k in keys:
            d = result.series[k]
            ax.loglog(d[:, 0], d[:, 1], "-" if kind == "spectrum" else "o-", lw=0.8, label=k.split("_", 1)[1])
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(title)
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        images.append((title, _png_data(fig)))
        plt.close(fig)
    if "rotation" in result.series:
        d = result.series["rotation"]
        fig, ax = plt.subplots(figsize=(5, 5))
        ax.plot(d[:, 1], d[:, 2], ".")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title("Lissajous (rotation)")
        ax.set_xlabel("Vx (codes)")
        ax.set_ylabel("Vy (codes)")
        fig.tight_layout()
        images.append(("Lissajous test diagram", _png_data(fig)))
        plt.close(fig)
    rows = "".join(f"<tr><td class='l'>{html.escape(k)}</td><td>{html.escape(_fmt(v))}</td>"
                   f"<td class='l'>{html.escape(datasheet_figure(k))}</td></tr>"
                   for k, v in figures.items() if k != "budget")
    budget = figures.get("budget") or {}
    brows = "".join(f"<tr><td class='l'>{html.escape(k)}</td><td>{v:.3f}</td></tr>"
                    for k, v in budget.get("terms", {}).items())
    pics = "".join(f"<h2>{html.escape(t)}</h2><img alt='{html.escape(t)}' src='data:image/png;base64,{b}'>"
                   for t, b in images)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>characterisation</title>
<style>{STYLE}</style></head><body><h1>Characterisation of {html.escape(str(figures.get('serial_number')))}</h1>
<h2>Figures</h2><table><tr><th>figure</th><th>value</th><th>KMZ52 data sheet (AN00022)</th></tr>{rows}</table>
<h2>Predicted error budget</h2><table><tr><th>term</th><th>deg</th></tr>{brows}
<tr><td class='l'><b>total</b></td><td>{budget.get('total_deg', 0):.3f}</td></tr></table>{pics}</body></html>
"""
    paths["html"] = directory / "report.html"
    write_atomic(paths["html"], page)
    return paths


_DATASHEET = (  # (figure name prefix, suffix, what the data sheet / the note says)
    ("sensitivity_tempco_", "_pct_per_k", "-0.31 %/K typ. (§5.5.7)"),
    ("coil_tempco_", "_pct_per_k", "0.01 %/K typ. for A_comp (§5.5.7)"),
    ("closed_loop_scale_tempco_", "_pct_per_k", "A_comp's 0.01 %/K, which the host corrects: 0 left nominally"),
    ("offset_drift_", "_uv_per_v_per_k", "±3 µV/V/K max. (§5.1)"),
    ("offset_", "_mv_per_v", "±1.5 mV/V max. (Table 1)"),
)


def datasheet_figure(name: str) -> str:
    """The data sheet's figure for a characterisation figure, or '' when it states none."""
    for prefix, suffix, text in _DATASHEET:
        if name.startswith(prefix) and name.endswith(suffix) and "repeatability" not in name \
                and "datasheet" not in name:
            return text
    return ""


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "-" if v is None else str(v)
