"""The perturbation matrix (issue 14): every real capture in the repository and simulated level turns.

Truth here is independent of the code under test: the clean capture's own fit is the
reference for its perturbed copies (the perturbations are known, see bench/algorithms/perturb.py), and
the simulated turns come from the simulator. Seeds are fixed.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.algorithms.fit import Cause, FitRefused, fit_ellipse, fit_ellipsoid, fit_reference_angle
from bench.algorithms.perturb import (
    CASES_2D,
    CASES_3D,
    HARD_IRON_BOUND,
    WRONG_AXIS_CASE,
    Reference,
    judge_case,
    outliers,
)
from bench.procedures.measure import read_field
from tests.bench.test_fit import DATASETS
from tests.conftest import open_sim

SEEDS = (1, 2, 3)
REAL = {"px4_mag_gauss.csv": None, "bazhin_mag_counts.csv": None, "ck_acc_mag_log.csv": (3, 4, 5)}


def _real(name: str) -> np.ndarray:
    m = np.loadtxt(DATASETS / name, delimiter=",", skiprows=1)
    cols = REAL[name]
    return m if cols is None else m[:, list(cols)]


@pytest.fixture(scope="module", params=sorted(REAL))
def real_reference(request) -> tuple[str, Reference]:
    m = _real(request.param)
    return request.param, Reference.from_fit(m, fit_ellipsoid(m))


@pytest.mark.parametrize("case_index", range(len(CASES_3D)), ids=[c.name for c, _ in CASES_3D])
def test_matrix_on_the_real_captures(real_reference, case_index: int) -> None:
    name, ref = real_reference
    case, make = CASES_3D[case_index]
    for seed in SEEDS:
        p = make(ref, np.random.default_rng(seed))
        verdict = judge_case(case, ref, lambda p=p: fit_ellipsoid(p.m))
        assert verdict.ok, f"{name}, {case.name}, seed {seed}: {verdict.why}"


@pytest.mark.parametrize("name", sorted(REAL))
def test_five_percent_outliers_leave_the_hard_iron_within_one_percent(name: str) -> None:
    m = _real(name)
    ref = Reference.from_fit(m, fit_ellipsoid(m))
    for seed in range(10):
        p = outliers(ref, 0.05, np.random.default_rng(100 + seed))
        fit = fit_ellipsoid(p.m)
        error = np.linalg.norm(np.array(fit.offset) - ref.center) / ref.strength
        assert error < HARD_IRON_BOUND, f"seed {seed}: {error:.2%}"
        injected = set(np.flatnonzero(np.any(p.m != ref.m, axis=1)).tolist())
        assert injected <= {i for i, reason in fit.excluded if reason == "outlier"}


def _level_turn(n: int = 144, seed: int = 3) -> tuple[np.ndarray, np.ndarray, object]:
    board, sim = open_sim(f"mock://?profile=worst&seed={seed}&axes=xyz")
    rng = np.random.default_rng(seed)
    psi = np.sort(rng.uniform(0, 360, n))
    rows = []
    for p in psi:
        sim.set_runtime("heading_deg", float(p))
        rows.append(read_field(board).field_a_per_m)
    return np.array(rows), psi, (board, sim)


@pytest.fixture(scope="module")
def level_turn() -> tuple[np.ndarray, np.ndarray, object]:
    return _level_turn()


MODELS_2D = {"ellipse": lambda m, h: fit_ellipse(m), "reference angle": lambda m, h: fit_reference_angle(m, h)}


@pytest.mark.parametrize("model", sorted(MODELS_2D))
@pytest.mark.parametrize("case_index", range(len(CASES_2D)), ids=[c.name for c, _ in CASES_2D])
def test_matrix_on_simulated_level_turns(level_turn, model: str, case_index: int) -> None:
    m3, psi, _ = level_turn
    fit = MODELS_2D[model]
    ref = Reference.from_fit(m3[:, :2], fit(m3[:, :2], psi), psi)
    case, make = CASES_2D[case_index]
    for seed in SEEDS:
        p = make(ref, np.random.default_rng(seed))
        verdict = judge_case(case, ref, lambda p=p: fit(p.m, p.headings))
        assert verdict.ok, f"{model}, {case.name}, seed {seed}: {verdict.why}"


@pytest.mark.parametrize("model", sorted(MODELS_2D))
def test_a_turn_on_the_wrong_axis_pair_is_refused_as_such(level_turn, model: str) -> None:
    m3, psi, _ = level_turn
    fit = MODELS_2D[model]
    ref = Reference.from_fit(m3[:, :2], fit(m3[:, :2], psi), psi)
    verdict = judge_case(WRONG_AXIS_CASE, ref, lambda: fit(m3[:, [0, 2]], psi))  # x and z given as x and y
    assert verdict.ok and verdict.cause == Cause.TURN_NOT_IN_PLANE.value


def test_known_angles_of_a_turn_about_x_are_refused_not_fitted(level_turn) -> None:
    """The first table's case: heading_deg given, but the board rolled instead of turning."""
    _, psi, (board, sim) = level_turn
    rows = []
    sim.set_runtime("heading_deg", 30.0)
    for p in psi:
        sim.set_runtime("roll_deg", float((p + 180.0) % 360.0 - 180.0))
        rows.append(read_field(board).field_a_per_m)
    sim.set_runtime("roll_deg", 0.0)
    m = np.array(rows)
    for readings in (m, m[:, :2]):  # with z: the in-plane fraction; without: the turn's flatness
        with pytest.raises(FitRefused) as info:
            fit_reference_angle(readings, psi)
        assert info.value.cause == Cause.TURN_NOT_IN_PLANE.value


def test_weights_are_honoured_and_zero_weight_is_no_reading() -> None:
    m = _real("px4_mag_gauss.csv")
    ref = Reference.from_fit(m, fit_ellipsoid(m))
    p = outliers(ref, 0.05, np.random.default_rng(7))
    bad = np.any(p.m != m, axis=1)
    weighted = fit_ellipsoid(p.m, weights=np.where(bad, 0.0, 1.0))
    # the outliers weighted out: the same fit as a capture without those rows (each kept row at its own time: the
    # drift estimate runs over row order), to rounding
    assert weighted.offset == pytest.approx(fit_ellipsoid(p.m[~bad], time_s=np.flatnonzero(~bad)).offset, abs=1e-9)
    heavier = fit_ellipsoid(m, weights=np.linspace(0.5, 2.0, len(m)))
    assert heavier.offset != pytest.approx(tuple(ref.center), abs=1e-9)
    assert np.linalg.norm(np.array(heavier.offset) - ref.center) / ref.strength < 0.05


@pytest.mark.parametrize("name", sorted(REAL))
def test_a_heading_column_beside_a_tumble_is_a_turn_not_in_the_plane(name: str) -> None:
    """The first table's case on real data: known angles written beside readings that tumble (z changes)."""
    m = _real(name)
    u = fit_ellipsoid(m).apply(m)
    psi = np.degrees(np.arctan2(-u[:, 1], u[:, 0])) % 360.0  # the heading each reading had, as a tool would write
    with pytest.raises(FitRefused) as info:
        fit_reference_angle(m, psi)
    assert info.value.cause == Cause.TURN_NOT_IN_PLANE.value
