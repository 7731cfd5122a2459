"""Calibration models against known distortions, the simulator's truth and real third-party captures."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bench.algorithms.direction import heading_deg
from bench.algorithms.fit import (
    FitLimits,
    FitRefused,
    Model,
    accel_tilt_from_level,
    align_heading,
    fit_bidirectional,
    fit_capture,
    fit_ellipse,
    fit_ellipsoid,
    fit_reference_angle,
    fit_sphere,
    magnitude_spread,
)
from bench.procedures.measure import read_field
from mocks.physics import small_rotation
from tests.conftest import open_sim

DATASETS = Path(__file__).resolve().parents[1] / "data" / "third_party"


def _datasets_dir() -> Path:
    """The third-party captures copied into the repository (tests/data/third_party, licences beside them)."""
    return DATASETS


def _wrap(x):
    return (np.asarray(x) + 180) % 360 - 180


def _ellipse_data(n: int = 72, noise: float = 0.0, seed: int = 0, arc_deg: float = 360.0):
    rng = np.random.default_rng(seed)
    psi = np.sort(rng.uniform(0, arc_deg, n))
    h = 18.8 * np.column_stack([np.cos(np.radians(psi)), -np.sin(np.radians(psi))])
    d = np.array([[1.04, 0.03], [-0.05, 0.93]])  # soft iron, ΔS, β and a small rotation together
    c = np.array([6.0, -3.5])
    return psi, h @ d.T + c + rng.normal(0, noise, (n, 2)), d, c


def test_bidirectional_is_eq13_on_the_simulator() -> None:
    board, sim = open_sim("mock://?profile=ideal&hard_iron_x_a_per_m=5&hard_iron_y_a_per_m=-3&heading_deg=37")
    first = np.array(read_field(board).field_a_per_m)
    sim.set_runtime("heading_deg", 217.0)
    second = np.array(read_field(board).field_a_per_m)
    result = fit_bidirectional(first, second)
    assert result.offset == pytest.approx((5.0, -3.0), abs=1e-3)
    assert result.field_strength == pytest.approx(48 * math.cos(math.radians(67)), rel=1e-4)


def test_ellipse_recovers_hard_iron_and_leaves_only_a_rotation() -> None:
    psi, m, d, c = _ellipse_data(noise=0.005)
    fit = fit_ellipse(m)
    assert fit.model == Model.ELLIPSE
    assert fit.offset == pytest.approx(tuple(c), abs=0.01)
    err = _wrap(fit.heading(m) - psi)
    assert np.std(err) < 0.05  # a constant rotation is all that is left
    aligned = align_heading(fit, m[:12], psi[:12])
    assert np.max(np.abs(_wrap(aligned.heading(m) - psi))) < 0.1
    assert fit.field_strength == pytest.approx(18.8 * math.sqrt(np.linalg.det(d)), rel=2e-3)
    assert fit.residual_rms < 1e-3
    assert all(s > 0 for s in fit.offset_sigma)


def test_reference_angle_recovers_the_full_2d_model() -> None:
    psi, m, d, c = _ellipse_data(noise=0.005)
    fit = fit_reference_angle(m, psi)
    assert fit.offset == pytest.approx(tuple(c), abs=0.01)
    assert np.max(np.abs(_wrap(fit.heading(m) - psi))) < 0.1
    corrected = fit.apply(m)
    assert np.linalg.norm(corrected, axis=1) == pytest.approx(np.full(len(m), fit.field_strength), rel=2e-3)


@pytest.mark.parametrize("arc, gate, cause", [(120.0, "coverage", "partial_coverage"),
                                              (360.0, "points", "too_few_points")])
def test_degenerate_rotations_are_refused_naming_the_gate(arc: float, gate: str, cause: str) -> None:
    if gate == "coverage":
        _, m, _, _ = _ellipse_data(n=40, arc_deg=arc, noise=0.01)
    else:  # six readings evenly round the circle: balanced, only too few
        psi = np.radians(np.arange(0, 360, 60.0))
        m = 18.8 * np.column_stack([np.cos(psi), -np.sin(psi)]) + np.array([6.0, -3.5])
    with pytest.raises(FitRefused) as info:
        fit_ellipse(m)
    assert info.value.gate.name == gate and info.value.cause == cause
    assert f"{info.value.gate.threshold:.4g}" in str(info.value)


def test_flagged_samples_are_kept_out_and_too_many_refused() -> None:
    psi, m, _, c = _ellipse_data(n=72, noise=0.005)
    m = m.copy()
    flags = np.zeros(len(m), dtype=bool)
    m[::12] += 500.0  # saturated readings
    flags[::12] = True
    fit = fit_ellipse(m, flags=flags)
    assert fit.n_excluded == 6 and fit.offset == pytest.approx(tuple(c), abs=0.02)
    flags[::3] = True
    with pytest.raises(FitRefused, match="flagged fraction"):
        fit_ellipse(m, flags=flags)


def test_expected_field_strength_gate() -> None:
    _, m, _, _ = _ellipse_data(noise=0.005)
    fit_ellipse(m, expected_strength=18.5)
    with pytest.raises(FitRefused, match="field strength deviation"):
        fit_ellipse(m, expected_strength=40.0)


def _ellipsoid_data(n: int = 300, noise: float = 0.0, seed: int = 1):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.array([[1.06, 0.02, -0.03], [0.02, 0.95, 0.04], [-0.03, 0.04, 1.01]])
    rot = small_rotation(0.02, -0.01, 0.03)
    c = np.array([-8.0, 4.0, 11.0])
    h = 48.0 * u
    return h, h @ (rot @ w).T + c + rng.normal(0, noise, (n, 3)), rot @ w, c


def test_ellipsoid_recovers_centre_and_shape() -> None:
    h, m, d, c = _ellipsoid_data(noise=0.01)
    fit = fit_ellipsoid(m)
    assert fit.offset == pytest.approx(tuple(c), abs=0.01)
    corrected = fit.apply(m)
    assert magnitude_spread(corrected) < 5e-4
    # what is left is a pure rotation: corrected = R h for some rotation R
    r, *_ = np.linalg.lstsq(h, corrected, rcond=None)
    assert np.allclose(r.T @ r, np.eye(3) * (fit.field_strength / 48.0) ** 2, atol=2e-3)


def test_geometric_refinement_beats_the_algebraic_fit() -> None:
    h, m, _, _ = _ellipsoid_data(noise=1.0, n=400)
    algebraic = fit_ellipsoid(m, refine=False)
    refined = fit_ellipsoid(m)
    # it lowers the geometric residual it minimises: by 0.08 % here (0.075..0.11 % over seeds 1..7), so a
    # refinement that did nothing (ratio 1) fails; on full coverage the shape itself is no better
    assert refined.residual_rms < algebraic.residual_rms * (1 - 5e-4)


def test_ellipsoid_refuses_a_level_only_capture() -> None:
    rng = np.random.default_rng(3)
    psi = rng.uniform(0, 2 * np.pi, 100)
    m = np.column_stack([18.8 * np.cos(psi), -18.8 * np.sin(psi), np.full(100, 44.0) + rng.normal(0, 0.01, 100)])
    with pytest.raises(FitRefused, match="direction spread"):
        fit_ellipsoid(m)


def test_accelerometer_tilt_from_a_level_capture() -> None:
    tilt = small_rotation(0.01, -0.02, 0.0)
    level = tilt.T @ np.array([0.0, 0.0, -1.0])  # what a tilted accelerometer reads on a level board
    r = accel_tilt_from_level([level] * 10)
    assert r @ level == pytest.approx([0.0, 0.0, -1.0], abs=1e-12)


# --- the real captures ------------------------------------------------------------------------------

def _load(name: str) -> np.ndarray:
    return np.loadtxt(_datasets_dir() / name, delimiter=",", skiprows=1)


def test_px4_capture_gives_px4s_hard_iron() -> None:
    m = _load("px4_mag_gauss.csv")
    fit = fit_ellipsoid(m)
    # PX4's own unit test (mag_calibration_test.cpp) expects about (-0.18, 0.05, -0.58) G
    assert fit.offset == pytest.approx((-0.18, 0.05, -0.58), abs=0.02)
    assert np.diag(np.array(fit.matrix)) / fit.matrix[0][0] == pytest.approx((1.0, 1.06, 0.94), abs=0.02)
    assert fit.field_strength == pytest.approx(0.36, abs=0.01)


@pytest.mark.parametrize("name, ours, sphere, algebraic", [
    ("px4_mag_gauss.csv", 0.033, 0.041, 0.032),
    ("bazhin_mag_counts.csv", 0.022, 0.043, 0.035),
])
def test_real_captures_fit_to_the_published_spread(name: str, ours: float, sphere: float, algebraic: float) -> None:
    m = _load(name)
    center, _ = fit_sphere(m)
    assert magnitude_spread(m - center) == pytest.approx(sphere, abs=0.0015)
    assert magnitude_spread(fit_ellipsoid(m, refine=False).apply(m)) == pytest.approx(algebraic, abs=0.0015)
    assert magnitude_spread(fit_ellipsoid(m).apply(m)) <= ours


def test_fit_capture_picks_the_model_from_the_columns() -> None:
    psi, m, _, _ = _ellipse_data(noise=0.005)
    assert fit_capture(m, heading_deg_known=psi).model == Model.REFERENCE_ANGLE
    assert fit_capture(m).model == Model.ELLIPSE
    _, m3, _, _ = _ellipsoid_data(noise=0.01)
    assert fit_capture(m3).model == Model.ELLIPSOID


def test_limits_are_adjustable() -> None:
    _, m, _, _ = _ellipse_data(n=40, arc_deg=200.0, noise=0.01)
    with pytest.raises(FitRefused):
        fit_ellipse(m)
    assert fit_ellipse(m, limits=FitLimits(min_coverage_2d=0.5, max_direction_imbalance=0.6)).model == Model.ELLIPSE


def test_headings_from_the_simulator_after_an_ellipse_fit() -> None:
    board, sim = open_sim("mock://?profile=worst&seed=8")
    rng = np.random.default_rng(8)
    readings = []
    for psi in rng.uniform(0, 360, 60):
        sim.set_runtime("heading_deg", float(psi))
        readings.append(read_field(board).field_a_per_m)
    fit = fit_ellipse(np.array(readings))
    ref = []
    for _ in range(10):
        sim.set_runtime("heading_deg", 0.0)
        ref.append(read_field(board).field_a_per_m)
    fit = align_heading(fit, ref, 0.0)
    raw_errors = []
    for psi in (10.0, 100.0, 200.0, 300.0):
        sim.set_runtime("heading_deg", psi)
        m = np.array(read_field(board).field_a_per_m)
        assert abs(_wrap(fit.heading(m)[0] - psi)) < 0.1
        raw_errors.append(_wrap(heading_deg(m[0], m[1]) - psi))
    assert np.sqrt(np.mean(np.square(raw_errors))) > 1.0  # the worst board needs the calibration


def test_every_third_party_capture_travels_with_its_licence_and_source() -> None:
    readme = (DATASETS / "README.md").read_text(encoding="utf-8")
    captures = sorted(p.name for p in DATASETS.glob("*.csv"))
    assert captures == ["bazhin_mag_counts.csv", "ck_acc_mag_log.csv", "px4_mag_gauss.csv",
                        "tomisuarez2_qmc5883l_filtered.csv"]
    for name in captures:
        assert f"`{name}`" in readme
    for licence in ("LICENSE-px4.txt", "LICENSE-bazhin.txt", "LICENSE-ck-explorer.txt", "LICENSE-tomisuarez2.txt"):
        assert (DATASETS / licence).stat().st_size > 500 and licence in readme


@pytest.mark.parametrize("n, accepted", [(12, True), (11, False)])
def test_the_2d_points_gate_is_what_decides_for_an_even_turn(n: int, accepted: bool) -> None:
    """12 readings evenly round the circle cover it (the largest gap is 30 degrees); 11 are too few."""
    psi = np.radians(np.arange(n) * 360.0 / n)
    d = np.array([[1.04, 0.03], [-0.05, 0.93]])
    m = 18.8 * np.column_stack([np.cos(psi), -np.sin(psi)]) @ d.T + np.array([6.0, -3.5])
    if accepted:
        fit = fit_ellipse(m)
        assert fit.offset == pytest.approx((6.0, -3.5), abs=1e-6)
        assert fit.gate("coverage").value == pytest.approx(1 - 30.0 / 360.0, abs=0.02)
    else:
        with pytest.raises(FitRefused) as info:
            fit_ellipse(m)
        assert info.value.gate.name == "points" and info.value.cause == "too_few_points"
