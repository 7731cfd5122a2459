"""Characterisation recovers the simulated board's true parameters; the report holds every figure."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench.cli import main
from bench.procedures.characterise import characterise
from mocks.stage import SimulatedStage
from tests import oracle
from tests.conftest import open_sim


def _truth(parameters: dict, nominal: oracle.Board) -> dict:
    """The figures characterisation must find, from AN00022's chain (tests/oracle.py) applied to the
    board's true parameters (`mock --describe`): what a host sees through the board's nominal gain."""
    true = oracle.Board.from_describe(parameters)
    tempcos = parameters["sensitivity_tempco_pct_per_k"]  # each axis draws its own
    out: dict = {"sensitivity_tempco_pct_per_k": (tempcos[0] + tempcos[1]) / 2.0}
    for i, axis in enumerate(("x", "y")):
        out[f"offset_{axis}_mv_per_v"] = oracle.host_offset_mv_per_v(true, nominal, i)
        out[f"bridge_to_adc_{axis}_mv_per_v_per_ka_per_m"] = \
            oracle.host_sensitivity_mv_per_v_per_ka_per_m(true, nominal, i)
        out[f"noise_{axis}_a_per_m"] = parameters["noise_a_per_m"]
    s_x, s_y = out["bridge_to_adc_x_mv_per_v_per_ka_per_m"], out["bridge_to_adc_y_mv_per_v_per_ka_per_m"]
    out["delta_s_pct"] = (s_y / s_x - 1.0) * 100.0  # the note's Delta S / S between the channels (eq. 7)
    return out


def _describe(url: str, capsys) -> dict:
    assert main(["mock", "--describe", url, "--json"]) == 0
    described: dict = json.loads(capsys.readouterr().out)
    return described


@pytest.mark.parametrize("url", [
    "mock://?profile=typical&seed=3&temperature_ramp_c_per_s=1",
    "mock://?profile=typical&seed=8&temperature_ramp_c_per_s=1",
    "mock://?profile=worst&seed=5&temperature_ramp_c_per_s=1",
])
def test_characterisation_recovers_the_true_parameters(url: str, capsys) -> None:
    board, sim = open_sim(url)
    result = characterise(board).figures
    truth = _truth(_describe(url, capsys)["parameters"], oracle.Board.nominal(board.info))
    for axis in ("x", "y"):
        assert result[f"offset_{axis}_mv_per_v"] == pytest.approx(truth[f"offset_{axis}_mv_per_v"], abs=0.02)
        key = f"bridge_to_adc_{axis}_mv_per_v_per_ka_per_m"
        assert result[key] == pytest.approx(truth[key], rel=0.005)
        assert result[f"noise_{axis}_a_per_m"] == pytest.approx(truth[f"noise_{axis}_a_per_m"], rel=0.10)
        assert result[f"flip_residue_after_{axis}_a_per_m"] < result[f"flip_residue_before_{axis}_a_per_m"]
    assert result["temperature_span_k"] >= 2.0
    assert result["sensitivity_tempco_pct_per_k"] == pytest.approx(truth["sensitivity_tempco_pct_per_k"], abs=0.02)
    assert result["delta_s_pct"] == pytest.approx(truth["delta_s_pct"], abs=0.1)
    # each axis's own tempco (the simulator draws one per axis within +/-0.05 of -0.31), the data sheet's beside
    parameters = _describe(url, capsys)["parameters"]
    for i, axis in enumerate(("x", "y")):
        assert result[f"sensitivity_tempco_{axis}_pct_per_k"] == pytest.approx(
            parameters["sensitivity_tempco_pct_per_k"][i], abs=0.015)
    assert result["sensitivity_tempco_datasheet_pct_per_k"] == -0.31
    # through the feedback loop the scale drifts by the coil's tempco less the host's 0.01 %/K correction:
    # within +/-0.001 %/K on these boards, against the open loop's -0.31 %/K
    assert result["mode"] == "feedback" and result["coil_tempco_datasheet_pct_per_k"] == 0.01
    x = result["closed_loop_scale_tempco_x_pct_per_k"]  # the board points north: x carries the field
    assert abs(x) < 0.005
    assert result["coil_tempco_x_pct_per_k"] == pytest.approx(parameters["coil_tempco_pct_per_k"][0], abs=0.004)


def test_characterise_open_loop_leaves_the_closed_loop_figures_out() -> None:
    board, _ = open_sim("mock://?profile=typical&seed=3&temperature_ramp_c_per_s=1")
    from bench.procedures.measure import MeasurementMode
    result = characterise(board, mode=MeasurementMode.OPEN_LOOP).figures
    assert result["mode"] == "open_loop" and "closed_loop_scale_tempco_x_pct_per_k" not in result
    assert result["sensitivity_tempco_x_pct_per_k"] is not None


def _steps(board, stage, *names: str) -> dict:
    """Some of characterise()'s steps, in its order: a test of one figure need not wait for all."""
    import bench.procedures.characterise as c
    out = c.Characterisation()
    for name in names:
        step = getattr(c, name)
        step(board, stage, out) if name == "rotation" else step(board, out)
    return out.figures


def _expected_density(p: dict) -> tuple[float, float, float]:
    """(noise per conversion, flipped-signal density, stream rate) of a simulated board, from its physics.

    Per conversion: the field noise noise_a_per_m and the ADC's quantisation, LSB^2/12 (the noise
    dithers it), the LSB referred to the field through supply, sensitivity and the x preamp gain.
    A flipped stream sample is one SET and one RESET conversion of each axis, 2 x (axes x
    conversion_time + flip_settle) long; the signal (SET - RESET)/2 has variance sigma^2 / 2, and
    white noise of variance v sampled at rate f has the one-sided density sqrt(2 v / f).
    """
    lsb_v = p["adc_full_scale_v"] / 2 ** (p["adc_bits"] - 1)
    volts_per_a_per_m = p["sensitivity_mv_per_v_per_ka_per_m"][0] / 1e6 * p["supply_v"] * p["preamp_gain"][0]
    per_conversion = math.sqrt(p["noise_a_per_m"] ** 2 + (lsb_v / volts_per_a_per_m) ** 2 / 12.0)
    period_s = 2 * (len(p["axes"]) * p["conversion_time_us"] + p["flip_settle_us"]) * 1e-6
    rate = 1.0 / period_s
    return per_conversion, math.sqrt(2.0 * per_conversion ** 2 / 2.0 / rate), rate


@pytest.mark.parametrize("url", [
    "mock://?profile=typical&seed=5",
    "mock://?profile=worst&seed=2&temperature_ramp_c_per_s=1&noise_a_per_m=0.05",
])
def test_noise_density_is_the_white_floor_the_physics_gives(url: str, capsys) -> None:
    board, _ = open_sim(url)
    result = _steps(board, None, "coil_sweeps", "noise")
    p = _describe(url, capsys)["parameters"]
    per_conversion, density, rate = _expected_density(p)
    assert result["stream_rate_per_s"] == pytest.approx(rate)
    for axis in ("x", "y"):
        # within 5 %: the median of a raw periodogram (ln 2 of the mean power: 17 % low) fails this
        assert result[f"noise_density_{axis}_a_per_m_per_rthz"] == pytest.approx(density, rel=0.05), axis
        assert result[f"noise_{axis}_a_per_m"] == pytest.approx(per_conversion, rel=0.05), axis
        assert result[f"noise_flipped_{axis}_a_per_m"] == pytest.approx(per_conversion / math.sqrt(2), rel=0.05)


def test_welch_density_of_known_white_noise_through_gaps_and_drift() -> None:
    """Gaussian noise of known sigma at 2000/s with a steep drift, cut by dropped samples: the
    density is sigma * sqrt(2 / rate) (one-sided), the gaps and the drift do not count."""
    from bench.procedures.characterise import contiguous_runs, welch_psd, white_density
    rng = np.random.default_rng(7)
    rate, sigma = 2000.0, 0.3
    counter = np.arange(20000)
    keep = np.ones(len(counter), bool)
    for start in (1500, 7000, 7300, 15000):
        keep[start:start + 37] = False  # dropped samples
    counter = counter[keep]
    x = rng.normal(0.0, sigma, len(counter)) + 5e-3 * counter  # drifting 10 units/s
    runs = contiguous_runs(counter)
    assert len(runs) == 5
    freqs, psd, segments = welch_psd([x[r] for r in runs], rate)
    assert segments > 100
    assert white_density(freqs, psd) == pytest.approx(sigma * math.sqrt(2.0 / rate), rel=0.03)
    # the variance is the PSD's integral up to Nyquist
    assert float(np.sum(psd[2:-1]) * (freqs[1] - freqs[0])) == pytest.approx(sigma ** 2, rel=0.05)


def _rotation_truth(p: dict) -> tuple[float, float]:
    """(beta, delta S in %) a level rotation sees on a simulated board: each sensor's direction
    behind the board's soft iron W (field at the board W h, sensed d . W h = (W^T d) . h), scaled
    by its sensitivity and preamp gain; only the horizontal part turns with the heading."""
    w = np.array(p["soft_iron"])
    d = np.array(p["sensor_directions"])
    e_x, e_y = (w.T @ d[0])[:2], (w.T @ d[1])[:2]
    cos_angle = float(e_x @ e_y / np.linalg.norm(e_x) / np.linalg.norm(e_y))
    beta = 90.0 - math.degrees(math.acos(cos_angle))
    gain = [p["sensitivity_mv_per_v_per_ka_per_m"][i] * p["preamp_gain"][i] for i in (0, 1)]
    ds = (gain[1] * np.linalg.norm(e_y)) / (gain[0] * np.linalg.norm(e_x)) - 1.0
    return beta, ds * 100.0


@pytest.mark.parametrize("url", [
    "mock://?profile=typical&seed=2&soft_iron_tol_pct=0",
    "mock://?profile=typical&seed=4&soft_iron_tol_pct=0",
    "mock://?profile=typical&seed=6&soft_iron_tol_pct=0",
    "mock://?profile=worst&seed=3&soft_iron_tol_pct=0&temperature_ramp_c_per_s=1",
])
def test_beta_and_delta_s_from_a_rotation_without_soft_iron(url: str, capsys) -> None:
    board, sim = open_sim(url)
    result = _steps(board, SimulatedStage(sim), "coil_sweeps", "rotation")
    truth = _describe(url, capsys)
    assert result["beta_incl_soft_iron_deg"] == pytest.approx(truth["parameters"]["beta_deg"], abs=0.1)
    if "temperature_ramp" not in url:  # warming, the two sensors' tempcos part their ratio a little
        assert result["rotation_delta_s_incl_soft_iron_pct"] == pytest.approx(truth["delta_s_pct"], abs=0.1)
        assert result["soft_iron_delta_s_pct"] == pytest.approx(0.0, abs=0.1)
    assert "beta_deg" not in result  # never a bare beta: it is named for what it holds


@pytest.mark.parametrize("seed", [5, 11])
def test_rotation_figures_hold_the_soft_iron_and_say_so(seed: int, capsys) -> None:
    """Typical seed 5: the sensors' beta 0.18 deg, 0.36 deg with the soft iron; delta S -5.0 %, -2.4 %."""
    url = f"mock://?profile=typical&seed={seed}"
    board, sim = open_sim(url)
    result = _steps(board, SimulatedStage(sim), "offsets", "coil_sweeps", "rotation", "predicted_budget")
    described = _describe(url, capsys)
    beta, ds = _rotation_truth(described["parameters"])
    # mock --describe states the same truth under characterise's names
    assert described["beta_incl_soft_iron_deg"] == pytest.approx(beta, abs=1e-9)
    assert described["rotation_delta_s_incl_soft_iron_pct"] == pytest.approx(ds, abs=1e-9)
    assert abs(beta - described["parameters"]["beta_deg"]) > 0.1 or abs(ds - described["delta_s_pct"]) > 0.5
    assert result["beta_incl_soft_iron_deg"] == pytest.approx(beta, abs=0.1)
    assert result["rotation_delta_s_incl_soft_iron_pct"] == pytest.approx(ds, abs=0.1)
    # the coil sweeps' delta S is the sensor chains' own; the rotation's over it is the soft iron's share
    assert result["delta_s_pct"] == pytest.approx(described["delta_s_pct"], abs=0.1)
    share = ((1 + ds / 100) / (1 + described["delta_s_pct"] / 100) - 1) * 100
    assert result["soft_iron_delta_s_pct"] == pytest.approx(share, abs=0.1)
    inputs = result["budget"]["inputs"]
    assert inputs["beta_deg"]["value"] == pytest.approx(abs(result["beta_incl_soft_iron_deg"]))
    assert "soft iron included" in inputs["beta_deg"]["source"]
    assert "soft iron included" in inputs["ds_pct"]["source"]


def test_the_report_holds_every_figure_and_plot(tmp_path, capsys) -> None:
    import datetime as dt

    import bench
    out = tmp_path / "char"
    # simulated time: the command's steps (sweeps, streams, the rotation) and the board's warming follow the one clock
    # host and board share in process, at no real time
    url = "mock://?profile=typical&soft_iron_tol_pct=0&temperature_ramp_c_per_s=1&simulated_time=true"
    code = main(["characterise", "--port", url, "--stage", "mock", "--out", str(out), "--json",
                 "--operator", "R. Tester", "--station-id", "bench-7"])
    printed = json.loads(capsys.readouterr().out)
    assert code == 0
    stored = json.loads((out / "figures.json").read_text())
    for key in ("offset_x_mv_per_v", "bridge_to_adc_y_mv_per_v_per_ka_per_m", "noise_x_a_per_m",
                "beta_incl_soft_iron_deg", "rotation_delta_s_incl_soft_iron_pct", "soft_iron_delta_s_pct",
                "delta_s_pct", "sensitivity_tempco_pct_per_k", "linearity_error_x_pct", "hysteresis_y_a_per_m",
                "noise_density_x_a_per_m_per_rthz", "noise_flipped_x_a_per_m", "flip_residue_after_x_a_per_m"):
        assert isinstance(stored[key], float) and math.isfinite(stored[key]), key
        assert printed[key] == stored[key]
    assert stored["budget"]["total_deg"] > 0
    described = _describe(url, capsys)["parameters"]
    trace = stored["traceability"]
    assert trace == printed["traceability"]
    today = dt.datetime.now(dt.UTC).date().isoformat()
    assert trace["date_utc"].startswith(today) and trace["port"] == url
    assert trace["board_serial"] == described["serial_number"] and trace["operator"] == "R. Tester"
    assert trace["station"] == "bench-7" and trace["software_version"] == f"compass-bench {bench.__version__}"
    page = (out / "report.html").read_text()
    for text in (described["serial_number"], f"compass-bench {bench.__version__}", today, "R. Tester", "bench-7",
                 "firmware version", "limits version"):
        assert text in page, text
    assert f"<td class='l'>{trace['firmware_version']}</td>" in page
    for title in ("Coil sweeps: residual from linear (linearity and hysteresis)",
                  "Noise spectral density of the flipped signal (Welch)", "Allan deviation of the flipped signal",
                  "Temperature during the run", "Lissajous test diagram"):
        assert f"<h2>{title}</h2><img" in page, title
    # every figure row: name, value, unit, meaning, data sheet; the data sheet's offset and sensitivity beside
    assert "<td class='l'>offset_x_mv_per_v</td>" in page and "±1.5 mV/V max. (Table 1)" in page
    assert "<td class='l'>A/m/√Hz</td>" in page and "16 (mV/V)/(kA/m) typ." in page
    assert "include the board's soft iron" in page
    sweep = (out / "sweep_x.csv").read_text()
    assert sweep.startswith("current_ma,field_a_per_m,") and "residual_up_a_per_m" in sweep
    # the rotation in field units: a circle of the horizontal earth field's radius (no soft iron here)
    rotation = np.loadtxt(out / "rotation.csv", delimiter=",", skiprows=1)
    radius = np.hypot(rotation[:, 3] - rotation[:, 3].mean(), rotation[:, 4] - rotation[:, 4].mean()).mean()
    assert radius == pytest.approx(48.0 * math.cos(math.radians(67.0)), rel=0.08)  # the nominal chain: within dS
    log = (out / "temperature_log.csv").read_text().splitlines()
    assert log[0] == "elapsed_s,temperature_c,step" and len(log) > 10


def test_a_steady_temperature_is_stated_not_plotted(tmp_path) -> None:
    from bench.procedures.characterise import Characterisation, offsets, traceability
    from bench.reports.characterise_report import write_characterisation
    board, _ = open_sim("mock://?profile=typical")
    out = Characterisation(trace=traceability(board))
    for _ in range(3):
        out.note_temperature(board)
        offsets(board, out)
    page = write_characterisation(out, tmp_path / "char")["html"].read_text()
    assert "Temperature steady during the run: 25.00 °C" in page
    assert "<h2>Temperature during the run</h2>" not in page
