"""Characterisation recovers the simulated board's true parameters; the report holds every figure."""

from __future__ import annotations

import json
import math

import pytest

from bench.characterise import characterise
from bench.cli import main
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
    from bench.procedures import MeasurementMode
    result = characterise(board, mode=MeasurementMode.OPEN_LOOP).figures
    assert result["mode"] == "open_loop" and "closed_loop_scale_tempco_x_pct_per_k" not in result
    assert result["sensitivity_tempco_x_pct_per_k"] is not None


@pytest.mark.parametrize("seed", [2, 4, 6])
def test_beta_from_a_rotation_on_typical_boards_without_soft_iron(seed: int) -> None:
    url = f"mock://?profile=typical&seed={seed}&soft_iron_tol_pct=0"
    board, sim = open_sim(url)
    result = characterise(board, SimulatedStage(sim)).figures
    assert result["beta_deg"] == pytest.approx(sim.params.beta_deg, abs=0.1)


def test_the_report_holds_every_figure_and_plot(tmp_path, capsys) -> None:
    out = tmp_path / "char"
    code = main(["characterise", "--port", "mock://?profile=typical&soft_iron_tol_pct=0&temperature_ramp_c_per_s=1",
                 "--stage", "mock", "--out", str(out), "--json"])
    printed = json.loads(capsys.readouterr().out)
    assert code == 0
    stored = json.loads((out / "figures.json").read_text())
    for key in ("offset_x_mv_per_v", "bridge_to_adc_y_mv_per_v_per_ka_per_m", "noise_x_a_per_m", "beta_deg",
                "delta_s_pct", "sensitivity_tempco_pct_per_k", "linearity_error_x_pct", "hysteresis_y_a_per_m",
                "noise_density_x_a_per_m_per_rthz", "flip_residue_after_x_a_per_m"):
        assert isinstance(stored[key], float) and math.isfinite(stored[key]), key
        assert printed[key] == stored[key]
    assert stored["budget"]["total_deg"] > 0
    page = (out / "report.html").read_text()
    for title in ("Sweep curves", "Noise spectral density", "Allan deviation", "Lissajous test diagram"):
        assert f"<h2>{title}</h2><img" in page
    assert (out / "sweep_x.csv").read_text().startswith("current_ma,")


def test_describe_uses_the_same_keys(capsys) -> None:
    url = "mock://?profile=worst&seed=1"
    truth = _describe(url, capsys)
    assert {"offset_x_mv_per_v", "bridge_to_adc_x_mv_per_v_per_ka_per_m", "sensitivity_tempco_pct_per_k",
            "noise_y_a_per_m", "beta_deg", "delta_s_pct"} <= truth.keys()
    # and its derived figures are the chain's: the bridge-to-ADC sensitivity through the nominal gain of 100
    board, _ = open_sim(url)
    expected = _truth(truth["parameters"], oracle.Board.nominal(board.info))
    for key in ("bridge_to_adc_x_mv_per_v_per_ka_per_m", "bridge_to_adc_y_mv_per_v_per_ka_per_m", "delta_s_pct"):
        assert truth[key] == pytest.approx(expected[key], rel=1e-9), key
