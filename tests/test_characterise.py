"""Characterisation recovers the simulated board's true parameters; the report holds every figure."""

from __future__ import annotations

import json
import math

import pytest

from bench.characterise import characterise
from bench.cli import main
from mocks.config import parse_mock_url
from mocks.physics import draw_parameters
from mocks.stage import SimulatedStage

from .conftest import open_sim


def _truth(url: str) -> dict:
    config = parse_mock_url(url)[1]
    return draw_parameters(config).characterisation_keys(config["preamp_gain"])


@pytest.mark.parametrize("url", [
    "mock://?profile=typical&seed=3&temperature_ramp_c_per_s=1",
    "mock://?profile=typical&seed=8&temperature_ramp_c_per_s=1",
    "mock://?profile=worst&seed=5&temperature_ramp_c_per_s=1",
])
def test_characterisation_recovers_the_true_parameters(url: str) -> None:
    board, sim = open_sim(url)
    result = characterise(board).figures
    truth = _truth(url)
    for axis in ("x", "y"):
        assert result[f"offset_{axis}_mv_per_v"] == pytest.approx(truth[f"offset_{axis}_mv_per_v"], abs=0.02)
        key = f"bridge_to_adc_{axis}_mv_per_v_per_ka_per_m"
        assert result[key] == pytest.approx(truth[key], rel=0.005)
        assert result[f"noise_{axis}_a_per_m"] == pytest.approx(truth[f"noise_{axis}_a_per_m"], rel=0.10)
        assert result[f"flip_residue_after_{axis}_a_per_m"] < result[f"flip_residue_before_{axis}_a_per_m"]
    assert result["temperature_span_k"] >= 2.0
    assert result["sensitivity_tempco_pct_per_k"] == pytest.approx(truth["sensitivity_tempco_pct_per_k"], abs=0.02)
    assert result["delta_s_pct"] == pytest.approx(truth["delta_s_pct"], abs=0.1)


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
    main(["mock", "--describe", "mock://?profile=worst&seed=1", "--json"])
    truth = json.loads(capsys.readouterr().out)
    assert {"offset_x_mv_per_v", "bridge_to_adc_x_mv_per_v_per_ka_per_m", "sensitivity_tempco_pct_per_k",
            "noise_y_a_per_m", "beta_deg", "delta_s_pct"} <= truth.keys()
