"""The failures real sensors have, added to real captures (issue 31): clipping at a rail, an offset that drifts,
a stuck axis, spikes. Each damaged capture's hard iron is judged against the clean capture's fit (the same
rows before the damage), never against what the code says about the damaged file; "the field" is the mean of
the clean fit's ellipsoid semi-axes. The QMC5883L capture is judged against an ellipsoid fitted here, in plain
numpy least squares."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from bench.algorithms.fit import Cause, FitLimits, FitRefused, FitResult, fit_ellipsoid
from tests.conftest import run_cli as run

DATASETS = Path(__file__).resolve().parents[1] / "data" / "third_party"
CAPTURES = ("px4_mag_gauss.csv", "bazhin_mag_counts.csv", "ck_acc_mag_log.csv")
FIELD_COLUMNS = {"ck_acc_mag_log.csv": slice(3, 6)}  # ax,ay,az,mx,my,mz


@cache
def _capture(name: str) -> np.ndarray:
    raw = np.loadtxt(DATASETS / name, delimiter=",", skiprows=1)
    return raw[:, FIELD_COLUMNS.get(name, slice(0, 3))]


def _semi_axes_mean(fit: FitResult) -> float:
    """Mean semi-axis of the fitted ellipsoid {m: |M (m - c)| = strength}: strength / the singular values of M."""
    return float(np.mean(fit.field_strength / np.linalg.svd(np.array(fit.matrix), compute_uv=False)))


@cache
def _clean(name: str) -> tuple[np.ndarray, float]:
    fit = fit_ellipsoid(_capture(name))
    return np.array(fit.offset), _semi_axes_mean(fit)


def _hard_iron_error(name: str, damaged: np.ndarray, truth_shift: np.ndarray | None = None) -> float:
    """|hard iron of the damaged capture - the clean capture's| / the field, or a refusal."""
    center, field = _clean(name)
    fit = fit_ellipsoid(damaged)
    want = center if truth_shift is None else center + truth_shift
    return float(np.linalg.norm(np.array(fit.offset) - want)) / field


def _clip(m: np.ndarray, axis: int, side: int, fraction: float) -> np.ndarray:
    """One axis clipped at a rail: the ``fraction`` of rows beyond it read the rail's value."""
    v = m.copy()
    if side > 0:
        v[:, axis] = np.minimum(v[:, axis], np.quantile(v[:, axis], 1 - fraction))
    else:
        v[:, axis] = np.maximum(v[:, axis], np.quantile(v[:, axis], fraction))
    return v


@pytest.mark.parametrize("fraction", [0.05, 0.15])
@pytest.mark.parametrize("name", CAPTURES)
def test_one_axis_clipped_either_side_keeps_the_hard_iron_or_is_refused_as_saturated(name: str,
                                                                                      fraction: float) -> None:
    m = _capture(name)
    n_rail = int(round(fraction * len(m)))
    for axis in range(3):
        for side in (1, -1):
            damaged = _clip(m, axis, side, fraction)
            try:
                fit = fit_ellipsoid(damaged)
            except FitRefused as exc:
                # allowed only where the rows left no longer cover the sphere, and named so
                assert exc.cause == Cause.SATURATED.value, (axis, side, str(exc))
                assert f"{'xyz'[axis]} at its {'upper' if side > 0 else 'lower'} rail" in str(exc)
                assert "without the saturated rows" in exc.gate.name
                continue
            center, field = _clean(name)
            error = float(np.linalg.norm(np.array(fit.offset) - center)) / field
            assert error < 0.01, (name, "xyz"[axis], side, fraction, error)
            saturated = {i for i, r in fit.excluded if r == "saturated"}
            rail = damaged[:, axis].max() if side > 0 else damaged[:, axis].min()
            assert saturated == set(np.flatnonzero(damaged[:, axis] == rail))  # the rail's rows, and no others
            assert len(saturated) >= n_rail


@pytest.mark.parametrize("name", CAPTURES)
def test_an_offset_drifting_10pct_of_the_field_in_any_direction_is_fitted_and_said(name: str) -> None:
    m = _capture(name)
    _, field = _clean(name)
    tau = np.arange(len(m)) / (len(m) - 1) - 0.5  # the record holds the capture's middle: tau 0
    for direction in ([1, 0, 0], [0, -1, 0], [0, 0, 1], [-1, 1, -1]):
        e = np.array(direction, dtype=float) / np.linalg.norm(direction)
        walk = 0.10 * field * e
        damaged = m + np.outer(tau, walk)
        try:
            fit = fit_ellipsoid(damaged)
        except FitRefused as exc:
            assert exc.cause == Cause.DRIFT.value
            continue
        drift = fit.extra["drift"]
        assert drift["fitted"] and drift["offset_at"] == "the capture's middle"
        assert any(n.startswith("linear drift fitted") for n in fit.notes)  # never silently
        assert _hard_iron_error(name, damaged) < 0.01, (name, direction)
    with pytest.raises(FitRefused) as info:  # refusing instead of fitting names the drift and its rate
        fit_ellipsoid(m + np.outer(tau, 0.10 * field * np.array([0.0, 0.0, 1.0])), limits=FitLimits(fit_drift=False))
    assert info.value.cause == Cause.DRIFT.value and "per 1,000 rows" in str(info.value)


@pytest.mark.parametrize("name", CAPTURES)
def test_an_axis_stuck_at_one_value_is_a_dead_axis_not_a_motion(name: str) -> None:
    m = _capture(name)
    for axis in range(3):
        stuck = m.copy()
        stuck[:, axis] = np.median(m[:, axis])
        with pytest.raises(FitRefused) as info:
            fit_ellipsoid(stuck)
        assert info.value.cause == Cause.DEAD_AXIS.value
        assert f"dead or stuck {'xyz'[axis]} sensor" in str(info.value) and "tilt" not in str(info.value)
    noisy = m.copy()  # stuck, but with the noise of a live ADC channel
    noisy[:, 2] = np.median(m[:, 2]) + np.random.default_rng(5).normal(0, 1e-3 * np.std(m[:, 2]), len(m))
    with pytest.raises(FitRefused, match="dead_axis"):
        fit_ellipsoid(noisy)


@pytest.mark.parametrize("name", CAPTURES)
def test_spikes_are_excluded_and_leave_the_hard_iron(name: str) -> None:
    m = _capture(name)
    center, field = _clean(name)
    rng = np.random.default_rng(11)
    spiked = m.copy()
    rows = rng.choice(len(m), size=max(3, len(m) // 20), replace=False)  # 5 % of the rows
    u = rng.normal(size=(len(rows), 3))
    spiked[rows] = center + field * rng.uniform(2.5, 4.0, (len(rows), 1)) * u / np.linalg.norm(u, axis=1)[:, None]
    fit = fit_ellipsoid(spiked)
    assert set(rows) <= {i for i, r in fit.excluded if r == "outlier"}
    assert float(np.linalg.norm(np.array(fit.offset) - center)) / field < 0.01


def test_a_level_turn_with_a_constant_vertical_is_still_a_partial_coverage() -> None:
    """A board turned level only: z is constant because it never tilted, and x, y go round one ellipse."""
    rng = np.random.default_rng(3)
    psi = rng.uniform(0, 2 * np.pi, 100)
    m = np.column_stack([18.8 * np.cos(psi), -18.8 * np.sin(psi), np.full(100, 44.0) + rng.normal(0, 0.01, 100)])
    with pytest.raises(FitRefused) as info:
        fit_ellipsoid(m)
    assert info.value.cause == Cause.PARTIAL_COVERAGE.value


# --- the QMC5883L capture: a third-party chip whose axes differ by 2.2 ----------------------------------------

QMC = DATASETS / "tomisuarez2_qmc5883l_filtered.csv"


def _independent_ellipsoid(m: np.ndarray) -> tuple[np.ndarray, float]:
    """Plain least squares of the general quadric a x^2 + ... + j = 0 (the smallest right singular vector), its
    centre and mean semi-axis: no robust start, no trimming, nothing of the code under test."""
    x, y, z = (m - m.mean(axis=0)).T
    d = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z, np.ones_like(x)])
    p = np.linalg.svd(d, full_matrices=False)[2][-1]
    q = np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])
    c = -np.linalg.solve(q, p[6:9])
    level = c @ q @ c - p[9]
    axes = np.sqrt(level / np.linalg.eigvalsh(q))
    return c + m.mean(axis=0), float(np.mean(axes))


def test_the_qmc5883l_capture_fits_with_its_axis_ratio_and_is_refused_without(capsys) -> None:
    m = np.loadtxt(QMC, delimiter=",", skiprows=3)
    center, field = _independent_ellipsoid(m)
    code, out, err = run(capsys, "fit", str(QMC), "--max-axis-ratio", "3", "--json")
    assert code == 0, err
    record = json.loads(out)
    assert np.linalg.norm(np.array(record["offset"]) - center) / field < 0.01
    assert record["report"]["gates_moved"] == {"max_axis_ratio": {"value": 3.0, "default": 2.0}}
    assert [p["text"] for p in record["report"]["preamble_lines"]] == ["Fs,50.00", "Initialization time,60"]
    code, out, err = run(capsys, "fit", str(QMC))
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "axis ratio is 2.2" in err and "--max-axis-ratio" in err and "distortion" in err


def test_the_qmc5883l_capture_fits_from_a_limits_file(tmp_path, capsys) -> None:
    limits = tmp_path / "limits.toml"
    limits.write_text("[fit]\nmax_axis_ratio = 3\n")
    code, out, err = run(capsys, "fit", str(QMC), "--fit-limits", str(limits), "--json")
    assert code == 0, err
    center, field = _independent_ellipsoid(np.loadtxt(QMC, delimiter=",", skiprows=3))
    assert np.linalg.norm(np.array(json.loads(out)["offset"]) - center) / field < 0.01
    limits.write_text("[fit]\nmax_axis_ration = 3\n")
    code, _, err = run(capsys, "fit", str(QMC), "--fit-limits", str(limits))
    assert code == 2 and "max_axis_ration" in err and "did you mean 'max_axis_ratio'" in err


@pytest.mark.slow
@pytest.mark.parametrize("name", CAPTURES)
def test_the_fuller_sweep_drift_in_every_axis_direction_and_spikes_up_to_10pct(name: str) -> None:
    """The slow tier: a 10 % walk along each of the six axis directions and the four body diagonals, and 1, 5 and
    10 % spikes over three seeds; each within 1 % of the field of the clean capture's hard iron."""
    m = _capture(name)
    center, field = _clean(name)
    tau = np.arange(len(m)) / (len(m) - 1) - 0.5
    directions = [s * e for e in np.eye(3) for s in (1, -1)] + [np.array(d) / np.sqrt(3) for d in
                                                                ([1, 1, 1], [-1, 1, 1], [1, -1, 1], [1, 1, -1])]
    for e in directions:
        assert _hard_iron_error(name, m + np.outer(tau, 0.10 * field * e)) < 0.01, (name, e)
    for fraction in (0.01, 0.05, 0.10):
        for seed in range(3):
            rng = np.random.default_rng(seed)
            spiked = m.copy()
            rows = rng.choice(len(m), size=max(3, int(fraction * len(m))), replace=False)
            u = rng.normal(size=(len(rows), 3))
            spiked[rows] = center + field * rng.uniform(2.5, 4.0, (len(rows), 1)) * u / np.linalg.norm(u, axis=1)[:,
                                                                                                              None]
            assert _hard_iron_error(name, spiked) < 0.01, (name, fraction, seed)


def test_a_declared_range_marks_readings_near_its_ends_saturated(tmp_path, capsys) -> None:
    """An ADC's full scale stated in the file ('# range: LO,HI', every axis): readings within 0.5 % of an end are
    saturated even where noise keeps them from one identical value; the hard iron stays with the clean capture's.
    PX4's y clipped at its 95th percentile, the highest of the three axes' (the full scale's top)."""
    m = _capture("px4_mag_gauss.csv")
    center, field = _clean("px4_mag_gauss.csv")
    rail = float(np.quantile(m[:, 1], 0.95))
    lo = float(m.min()) - 0.02  # below every reading by more than the margin
    assert float(np.delete(m, 1, axis=1).max()) < rail - 0.005 * (rail - lo)
    clipped = m[:, 1] > rail
    damaged = m.copy()
    damaged[clipped, 1] = rail - np.random.default_rng(2).uniform(0.0, 0.003 * (rail - lo), int(clipped.sum()))
    path = tmp_path / "ranged.csv"
    rows = "".join(",".join(repr(float(x)) for x in r) + "\n" for r in damaged)
    path.write_text(f"# unit: G\n# range: {lo!r},{rail!r}\nx,y,z\n" + rows)
    code, out, err = run(capsys, "fit", str(path), "--json")
    assert code == 0, err
    record = json.loads(out)
    saturated = {e["row"] for e in record["report"]["excluded"] if e["reason"] == "saturated"}
    assert set(np.flatnonzero(clipped)) <= saturated
    assert np.linalg.norm(np.array(record["offset"]) - center) / field < 0.01
    code, _, err = run(capsys, "fit", str(path), "--range", "5,1")
    assert code == 2 and "LO must be below HI" in err
