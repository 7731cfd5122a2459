"""Tilt: pitch and roll from gravity, compensation through the accelerometer path, eq. 14."""

from __future__ import annotations

import numpy as np
import pytest

from bench.algorithms.tilt import horizontal_components, pitch_roll_deg, tilt_error_eq14_deg, tilt_error_worst_deg
from bench.procedures.measure import read_heading
from tests import oracle
from tests.conftest import open_sim

INCLINATION = 67.0


def test_pitch_and_roll_from_specific_force() -> None:
    for pitch in (-60, -10, 0, 25, 60):
        for roll in (-60, -5, 0, 30, 60):
            f = np.array(oracle.specific_force_g(pitch, roll))  # PROTOCOL.md §10
            p, r = pitch_roll_deg(f)
            assert (float(p), float(r)) == pytest.approx((pitch, roll), abs=1e-9)


def test_horizontal_components_undo_pitch_and_roll() -> None:
    h = np.array([18.75, 0.0, 44.18])
    for psi, pitch, roll in [(10, 30, -20), (200, -45, 60), (300, 60, 60)]:
        b = np.array(oracle.board_frame(h, psi, pitch, roll))
        xh, yh = horizontal_components(b, pitch, roll)
        assert (float(xh), float(yh)) == pytest.approx((h[0] * np.cos(np.radians(psi)),
                                                        -h[0] * np.sin(np.radians(psi))), abs=1e-9)


@pytest.mark.parametrize("pitch", [-60, -30, 0, 30, 60])
@pytest.mark.parametrize("roll", [-60, -20, 0, 45, 60])
def test_tilt_compensated_heading_on_an_ideal_three_axis_board(pitch: float, roll: float) -> None:
    board, sim = open_sim(f"mock://?profile=ideal&axes=xyz&accelerometer=1&pitch_deg={pitch}&roll_deg={roll}")
    for psi in (0.0, 95.0, 222.0, 315.0):
        sim.set_runtime("heading_deg", psi)
        reading = read_heading(board, averaging=1)
        assert reading.tilt_compensated
        assert abs((reading.heading_deg - psi + 180) % 360 - 180) < 0.1
        assert reading.pitch_deg == pytest.approx(pitch, abs=0.01)
        assert reading.roll_deg == pytest.approx(roll, abs=0.01)


@pytest.mark.parametrize("tau", [5.0, 10.0, 20.0])
def test_uncompensated_error_matches_eq14_in_the_note_geometry(tau: float) -> None:
    """Roll about the heading axis at heading 0° and 180°, read without tilt compensation."""
    board, sim = open_sim(f"mock://?profile=ideal&axes=xyz&roll_deg={tau}")
    for psi in (0.0, 180.0):
        sim.set_runtime("heading_deg", psi)
        b = read_heading(board, averaging=1).field_a_per_m
        uncompensated = np.degrees(np.arctan2(-b[1], b[0])) % 360
        error = (uncompensated - psi + 180) % 360 - 180
        assert abs(error) == pytest.approx(oracle.tilt_error_eq14_deg(tau, INCLINATION), abs=0.01)


def test_worst_case_exceeds_eq14_and_equals_it_where_eq14_is_exact() -> None:
    for tau in (2.0, 10.0, 20.0):
        eq14 = oracle.tilt_error_eq14_deg(tau, INCLINATION)
        assert float(tilt_error_eq14_deg(tau, INCLINATION)) == pytest.approx(eq14, abs=1e-9)
        worst = tilt_error_worst_deg(tau, INCLINATION)
        assert worst >= eq14 - 1e-6
    # beyond 90° - δ a nose-up board can read backwards: the computed worst case says so
    assert tilt_error_worst_deg(30.0, INCLINATION) == pytest.approx(180.0, abs=1.0)
