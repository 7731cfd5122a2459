"""Direction determination against the note's eq. 11 case table, Figure 18 and float atan2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.algorithms.direction import (
    Segment,
    cordic_atan2_q16,
    cordic_heading_deg,
    heading_deg,
    segment,
    segment_of_heading,
)


def note_eq11(vx: float, vy: float) -> float:
    """AN00022 eq. 11, case by case, as printed."""
    if vx == 0:
        return 270.0 if vy > 0 else 90.0
    a = math.degrees(math.atan(vy / vx))
    if vx > 0 and vy > 0:
        return 360.0 - a
    if vx > 0 and vy <= 0:
        return -a
    return 180.0 - a


@pytest.mark.parametrize("vx, vy", [(1, 0.5), (1, -0.5), (-1, 0.5), (-1, -0.5), (0, 1), (0, -1), (1, 0),
                                    (-1, 0), (3, -1e-9), (1e-12, 2)])
def test_heading_matches_the_note_case_table(vx: float, vy: float) -> None:
    assert heading_deg(vx, vy) == pytest.approx(note_eq11(vx, vy) % 360.0, abs=1e-9)


def test_heading_is_vectorised_and_covers_the_circle() -> None:
    psi = np.linspace(0, 359.99, 3600)
    vx, vy = 18.8 * np.cos(np.radians(psi)), -18.8 * np.sin(np.radians(psi))  # a level board's signals
    got = heading_deg(vx, vy)
    assert got.shape == psi.shape
    assert np.max(np.abs((got - psi + 180) % 360 - 180)) < 1e-9
    assert np.all((got >= 0) & (got < 360))
    assert np.isnan(heading_deg(0.0, 0.0))


def test_eight_segments_by_thresholds() -> None:
    for psi in np.arange(0.25, 360, 1.0):  # never on a boundary
        vx, vy = math.cos(math.radians(psi)), -math.sin(math.radians(psi))
        expected = Segment(int(((psi + 22.5) % 360) // 45))
        assert segment(vx * 7.0, vy * 7.0, amplitude=7.0) == expected, psi
        assert segment(vx, vy) == expected
        assert segment_of_heading(psi) == expected
    assert segment(math.cos(math.radians(22.4)), -math.sin(math.radians(22.4))) == Segment.N
    assert segment(math.cos(math.radians(22.6)), -math.sin(math.radians(22.6))) == Segment.NE
    assert segment(0.0, -1.0) == Segment.E and segment(0.0, 1.0) == Segment.W


def test_cordic_error_below_0_01_deg_over_the_full_circle() -> None:
    worst = 0.0
    for scale in (40.0, 3.0e3, 2.0e5, 1.5e9):  # small ADC codes to near int32 full scale
        for a in np.linspace(-180, 180, 7201):
            x = int(round(scale * math.cos(math.radians(a))))
            y = int(round(scale * math.sin(math.radians(a))))
            if x == 0 and y == 0:
                continue
            got = cordic_atan2_q16(y, x) / 65536.0
            ref = math.degrees(math.atan2(y, x))
            worst = max(worst, abs((got - ref + 180) % 360 - 180))
    assert worst < 0.01


def test_cordic_heading_uses_the_same_sign_as_eq11() -> None:
    for psi in (0.0, 45.0, 90.0, 180.0, 270.0, 359.0):
        vx = int(round(1e5 * math.cos(math.radians(psi))))
        vy = int(round(-1e5 * math.sin(math.radians(psi))))
        assert (cordic_heading_deg(vx, vy) - psi + 180) % 360 - 180 == pytest.approx(0, abs=0.01)
