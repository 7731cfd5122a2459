"""The error budget against Table 2, and true north against NOAA's WMM2025 test values."""

from __future__ import annotations

import math

import pytest

from bench.algorithms.budget import (
    budget,
    interference_error_deg,
    nonorthogonality_error_deg,
    offset_error_deg,
    quantisation_error_deg,
    sensitivity_error_deg,
)
from bench.algorithms.truenorth import decimal_year, declination_from_true_north_reading, true_heading_deg, wmm_field


def test_table2_linear_factors() -> None:
    assert offset_error_deg(1.0) == pytest.approx(0.81, abs=0.005)  # "about 0.8 deg per % offset"
    assert sensitivity_error_deg(1.0) == pytest.approx(0.29, abs=0.005)  # "about 0.3 deg per % dS"
    assert nonorthogonality_error_deg(1.0) == pytest.approx(1.00, abs=0.005)  # "1 deg per degree of beta"
    assert interference_error_deg(1.0) == pytest.approx(offset_error_deg(1.0))


def test_exact_values_where_the_linear_factors_fail() -> None:
    assert sensitivity_error_deg(10.0) == pytest.approx(2.73, abs=0.005)  # not 3 deg
    # the exact closed form for the sensitivity row: max |a - atan(k tan a)| = atan((k - 1) / (2 sqrt(k)))
    k = 1.10
    assert sensitivity_error_deg(10.0) == pytest.approx(math.degrees(math.atan((k - 1) / (2 * math.sqrt(k)))),
                                                        abs=1e-6)
    # an offset of p on both channels: max error asin(p sqrt 2) when p sqrt 2 < 1
    assert offset_error_deg(10.0) == pytest.approx(math.degrees(math.asin(0.1 * math.sqrt(2))), abs=1e-6)


def test_quantisation_worst_case() -> None:
    # +/- half an LSB on both channels at amplitude A: at most asin((sqrt 2 / 2) / A)
    amplitude = 0.1 * (2 ** 15 - 1)
    assert quantisation_error_deg(16, 10.0) == pytest.approx(math.degrees(math.asin(math.sqrt(0.5) / amplitude)),
                                                             rel=1e-3)


def test_budget_terms_and_root_sum_square() -> None:
    result = budget(offset_pct=1, ds_pct=1, beta_deg=1, interference_pct=2, declination_error_deg=-0.5,
                    tilt_deg=5, inclination_deg=67, adc_bits=12, signal_fs_pct=50)
    terms = result["terms"]
    assert set(terms) == {"offset", "sensitivity", "nonorthogonality", "interference", "declination", "tilt",
                          "tilt_worst", "quantisation"}
    assert terms["declination"] == 0.5
    assert terms["tilt"] == pytest.approx(11.603, abs=5e-4)  # eq. 14: atan(tan 67 deg * sin 5 deg) = atan(0.205323)
    assert terms["tilt_worst"] >= terms["tilt"]
    expected = math.sqrt(sum(v * v for k, v in terms.items() if k != "tilt_worst"))
    assert result["total_deg"] == pytest.approx(expected)


def test_budget_needs_pairs() -> None:
    with pytest.raises(ValueError):
        budget(tilt_deg=5)
    with pytest.raises(ValueError):
        budget(adc_bits=12)


# NOAA's published WMM2025 test values: year, altitude km, latitude, longitude, X, Y, Z nT, declination deg
WMM2025_TEST_VALUES = [
    (2025.0, 0.0, 80.0, 0.0, 6521.6, 145.9, 54791.5, 1.28),
    (2025.0, 0.0, 0.0, 120.0, 39677.8, -109.6, -10580.2, -0.16),
    (2025.0, 0.0, -80.0, 240.0, 6117.5, 15751.9, -52022.5, 68.78),
    (2025.0, 100.0, 80.0, 0.0, 6216.0, 92.4, 52598.8, 0.85),
    (2025.0, 100.0, 0.0, 120.0, 37688.6, -96.2, -10152.1, -0.15),
    (2025.0, 100.0, -80.0, 240.0, 5907.6, 14780.3, -49540.7, 68.21),
    (2027.5, 0.0, 80.0, 0.0, 6500.8, 294.5, 54869.4, 2.59),
    (2027.5, 0.0, 0.0, 120.0, 39701.6, -167.4, -10381.8, -0.24),
    (2027.5, 0.0, -80.0, 240.0, 6200.7, 15730.3, -51783.7, 68.49),
    (2027.5, 100.0, 80.0, 0.0, 6196.7, 233.8, 52670.5, 2.16),
    (2027.5, 100.0, 0.0, 120.0, 37711.5, -148.7, -9969.8, -0.23),
    (2027.5, 100.0, -80.0, 240.0, 5984.0, 14760.1, -49317.7, 67.93),
]


@pytest.mark.parametrize("year, alt, lat, lon, x, y, z, dec", WMM2025_TEST_VALUES)
def test_wmm2025_against_noaa(year, alt, lat, lon, x, y, z, dec) -> None:
    f = wmm_field(lat, lon, alt, year)
    assert f.declination_deg == pytest.approx(dec, abs=0.01)
    assert (f.north_nt, f.east_nt, f.down_nt) == pytest.approx((x, y, z), abs=0.1)
    h = math.hypot(x, y)
    assert f.inclination_deg == pytest.approx(math.degrees(math.atan2(z, h)), abs=0.01)
    assert f.horizontal_intensity_nt == pytest.approx(h, abs=0.2)
    assert f.total_intensity_nt == pytest.approx(math.sqrt(h * h + z * z), abs=0.2)


def test_wmm_warns_in_the_blackout_zone_near_the_magnetic_pole() -> None:
    f = wmm_field(86.0, 140.0, 0.0, 2026.0)
    assert f.warning is not None and "zone" in f.warning
    assert wmm_field(53.55, 10.0, 0.0, 2026.0).warning is None


def test_wmm_refuses_dates_and_places_outside_the_model() -> None:
    with pytest.raises(ValueError, match="life span"):
        wmm_field(0, 0, 0, 2031.0)
    with pytest.raises(ValueError, match="latitude"):
        wmm_field(91, 0, 0, 2026.0)
    with pytest.raises(ValueError, match="YYYY-MM-DD"):
        decimal_year("14/12/2026")


def test_declination_by_pointing_at_true_north() -> None:
    # with east declination 10 deg, true north is magnetic 350: the board reads 350
    assert declination_from_true_north_reading([349.9, 350.1, 350.0]) == pytest.approx(10.0, abs=1e-9)
    assert declination_from_true_north_reading(5.0) == pytest.approx(-5.0)
    assert float(true_heading_deg(350.0, 10.0)) == pytest.approx(0.0)
    assert decimal_year("2026-07-02") == pytest.approx(2026.5, abs=0.002)
