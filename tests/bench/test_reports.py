"""Station and board reports: what a quality office reads. Runs with known figures, the limits they
were judged against, and the statistics computed here from their definitions."""

from __future__ import annotations

import math
import re
import statistics

import numpy as np
import pytest

from bench.cli import main
from bench.reports.report import board_report, heading_error_figure, station_report
from bench.station.outcome import CalibrationState, Judgement, Verdict
from bench.station.results import MeasurementRow, ResultsStore, RunRecord, summarise
from bench.station.station import BoardOutcome

# (value, verdict) of offset_x_mv_per_v on limits -1.5..1.5 with a 0.15 marginal band
OFFSETS = [(0.10, Judgement.PASS), (1.40, Judgement.MARGINAL), (-0.30, Judgement.PASS), (1.80, Judgement.FAIL),
           (-1.42, Judgement.MARGINAL)]


def _run(i: int, value: float, judgement: Judgement, **kw) -> RunRecord:
    verdict = {Judgement.PASS: Verdict.PASS, Judgement.MARGINAL: Verdict.MARGINAL, Judgement.FAIL: Verdict.FAIL}
    rows = [MeasurementRow("offset_x_mv_per_v", value, "mV/V", -1.5, 1.5, judgement),
            MeasurementRow("verify_max_error_deg", 0.1 + 0.01 * i, "deg", None, 0.5, Judgement.PASS)]
    return RunRecord(f"SN-{i:03d}", "fw-2.3", "0.1.0", "line-9", "pat", "1", f"/dev/ttyUSB{i}",
                     f"2026-12-22T10:0{i}:00+00:00", f"2026-12-22T10:0{i}:30+00:00", "limits-7",
                     verdict[judgement], rows, ["offset_x_mv_per_v"] if judgement is Judgement.FAIL else [], **kw)


@pytest.fixture
def runs(tmp_path) -> list[dict]:
    store = ResultsStore(f"sqlite:///{tmp_path / 'r.sqlite'}")
    for i, (value, judgement) in enumerate(OFFSETS):
        store.record(_run(i, value, judgement))
    rows = store.runs()
    store.close()
    return rows


def test_station_report_has_limits_marginal_counts_cpk_with_n_and_charts(runs, tmp_path) -> None:
    summary = summarise(runs)
    page = station_report(summary, runs, tmp_path / "s.html", source="test").read_text()
    values = [v for v, _ in OFFSETS]
    mean, sigma = statistics.mean(values), statistics.stdev(values)
    expected_cpk = min(1.5 - mean, mean + 1.5) / (3 * sigma)
    row = re.search(r"<td class='l'>offset_x_mv_per_v</td>(.*?)</tr>", page).group(1)
    cells = re.findall(r"<td[^>]*>(.*?)</td>", row)
    # unit, n, mean, std, min, max, LSL, USL, MARGINAL, FAIL, Cpk
    assert cells[0] == "mV/V" and cells[1] == "5"
    assert float(cells[2]) == pytest.approx(mean, rel=1e-4) and float(cells[3]) == pytest.approx(sigma, rel=1e-2)
    assert (cells[6], cells[7], cells[8], cells[9]) == ("-1.5", "1.5", "2", "1")
    assert cells[10].startswith(f"{expected_cpk:.2f} (n = 5") and "indicative only" in cells[10]
    assert "<th>LSL</th><th>USL</th><th>MARGINAL</th>" in page
    assert "2 PASS, 2 MARGINAL" in page and "1 FAIL" in page
    assert "<img alt='offset_x_mv_per_v'" in page and "<img alt='verify_max_error_deg'" in page
    for text in ("line-9", "pat", "limits-7", "fw-2.3", "compass-bench"):
        assert text in page, text


def test_cpk_with_enough_values_is_not_flagged(tmp_path) -> None:
    rng = np.random.default_rng(3)
    store = ResultsStore(f"sqlite:///{tmp_path / 'r.sqlite'}")
    for i, value in enumerate(rng.normal(0.0, 0.2, 31)):
        store.record(_run(i % 10, float(value), Judgement.PASS))
    rows = store.runs()
    p = summarise(rows)["parameters"]["offset_x_mv_per_v"]
    assert p["n"] == 31 and p["cpk_small_n"] is False
    low, high = p["cpk_interval"]
    # Bissell's approximation, from its formula
    half = 1.96 * math.sqrt(1 / (9 * 31) + p["cpk"] ** 2 / (2 * 30))
    assert (low, high) == pytest.approx((p["cpk"] - half, p["cpk"] + half))
    page = station_report(summarise(rows), rows, tmp_path / "s.html").read_text()
    row = re.search(r"<td class='l'>offset_x_mv_per_v</td>(.*?)</tr>", page).group(1)
    assert "(n = 31" in row and "indicative" not in row


@pytest.mark.parametrize("state, words", [
    (CalibrationState.OLD, "Nothing written: the board keeps the calibration it had"),
    (CalibrationState.NONE, "No calibration on the board"),
    (CalibrationState.RESTORED, "not in force"),
    (CalibrationState.UNKNOWN, "could not be asked"),
])
def test_a_report_that_wrote_nothing_says_so(state: CalibrationState, words: str, tmp_path) -> None:
    run = _run(3, 1.8, Judgement.FAIL, calibration_state=state, error="stopped after fit: limits failed")
    html_path, _ = board_report(BoardOutcome(run), tmp_path)
    page = html_path.read_text()
    assert "{}" not in page and words in page
    assert "<th>LSL</th><th>USL</th>" in page
    for text in ("/dev/ttyUSB3", "SN-003", "fw-2.3", "compass-bench 0.1.0", "limits-7", "pat", "line-9",
                 "2026-12-22T10:03:00"):
        assert text in page, text


def test_a_written_calibration_is_shown_as_written(tmp_path) -> None:
    run = _run(1, 0.1, Judgement.PASS, calibration_state=CalibrationState.NEW,
               calibration={"model": "REFERENCE_ANGLE", "field_strength": 19.0})
    page = board_report(BoardOutcome(run), tmp_path)[0].read_text()
    assert "read back identical" in page and "REFERENCE_ANGLE" in page


def test_heading_error_plot_has_the_limit_and_45_degree_ticks() -> None:
    from bench.reports.plots import _pyplot
    plt = _pyplot()
    run = _run(1, 0.1, Judgement.PASS)
    outcome = BoardOutcome(run, verify=[(22.5 + 45 * k, 0.02 * (-1) ** k) for k in range(8)])
    fig = heading_error_figure(plt, outcome)
    try:
        ax = fig.axes[0]
        assert list(ax.get_xticks()) == [0, 45, 90, 135, 180, 225, 270, 315, 360]
        levels = sorted(line.get_ydata()[0] for line in ax.get_lines() if len(set(line.get_ydata())) == 1)
        assert -0.5 in levels and 0.5 in levels  # verify_max_error_deg's USL, both signs
    finally:
        plt.close(fig)


def test_results_prints_a_header_and_what_it_wrote(runs, tmp_path, capsys) -> None:
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    csv_path, report = tmp_path / "runs.csv", tmp_path / "summary.html"
    assert main(["results", "--db", db, "--csv", str(csv_path), "--report", str(report)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:3] == ["run", "serial", "verdict"]
    assert f"wrote {csv_path}: 5 runs, one row each (--csv)" in lines
    assert f"wrote {report}: the station report of 5 runs (--report)" in lines
    assert csv_path.read_text().count("\n") == 6 and report.is_file()
    assert main(["results", "--db", db]) == 0
    assert "wrote nothing" in capsys.readouterr().out.splitlines()[-1]


def test_a_tumble_is_drawn_in_three_projections_with_the_soft_iron_matrix() -> None:
    """Readings on a sphere of 48 A/m through a known soft iron W and hard iron: the figure has the
    x-y, x-z and y-z projections raw and corrected, and prints M = W^-1 and W itself."""
    from bench.reports.plots import _pyplot, lissajous_figure
    plt = _pyplot()
    rng = np.random.default_rng(1)
    v = rng.normal(size=(300, 3))
    v = 48.0 * v / np.linalg.norm(v, axis=1)[:, None]
    w = np.array([[1.05, 0.03, 0.0], [0.03, 0.97, 0.01], [0.0, 0.01, 1.0]])
    hard = np.array([5.0, -3.0, 2.0])
    raw = v @ w.T + hard
    m = np.linalg.inv(w)
    fig = lissajous_figure(plt, raw, (raw - hard) @ m.T, strength=48.0, matrix=m, offset=hard)
    try:
        titles = sorted(ax.get_title() for ax in fig.axes)
        assert titles == sorted(f"{kind}, {p}" for kind in ("raw", "corrected") for p in ("x-y", "x-z", "y-z"))
        text = "\n".join(t.get_text() for t in fig.texts)
        assert f"{m[0][0]:+.4f}" in text and f"{m[0][1]:+.4f}" in text
        assert "soft iron" in text and "[+1.0500, +0.0300, " in text and "+5.000, -3.000, +2.000" in text
    finally:
        plt.close(fig)
    level = lissajous_figure(plt, raw[:, :2], None)
    try:
        assert [ax.get_title() for ax in level.axes] == ["raw, x-y"]
    finally:
        plt.close(level)


def test_fit_draws_a_real_tumble(tmp_path, capsys) -> None:
    """PX4's logged magnetometer tumble (tests/data/third_party): fit --png draws it, the PNG whole."""
    from pathlib import Path
    data = Path(__file__).resolve().parents[1] / "data" / "third_party" / "px4_mag_gauss.csv"
    png = tmp_path / "px4.png"
    assert main(["fit", str(data), "--unit", "G", "--png", str(png), "--json"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    bad = tmp_path / "arc.csv"  # a quarter turn: the fit refuses, the picture still shows why
    angles = np.radians(np.linspace(0, 80, 30))
    bad.write_text("x,y\n" + "".join(f"{20 * math.cos(a):.4f},{20 * math.sin(a):.4f}\n" for a in angles))
    assert main(["fit", str(bad), "--unit", "A/m", "--png", str(tmp_path / "arc.png")]) == 2
    assert (tmp_path / "arc.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
