"""System accuracy (AN00022 §10, Table 2, eq. 16): each error source's maximum azimuth error, exactly.

The note gives linear factors (0.8 °/% offset, 0.3 °/% ΔS, 1 °/° β); they fail for larger
errors (ΔS = 10 % gives 2.73°, not 3°). Here every term is the maximum over the full
circle of the error formula of Table 2, evaluated numerically and refined, and the total
is their root-sum-square (eq. 16). Table 2 is written for Vy = +Vmax sin α; the maxima
do not depend on that sign.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np

from bench.algorithms.direction import wrap_deg
from bench.algorithms.tilt import tilt_error_eq14_deg, tilt_error_worst_deg

GRID = np.radians(np.linspace(0.0, 360.0, 72001))


def _max_error_deg(measured: Callable[[np.ndarray], np.ndarray]) -> float:
    """max over α of |α - measured(α)|: a dense grid, then golden-section refinement around the peak."""
    err = np.abs(wrap_deg(np.degrees(GRID - measured(GRID))))
    i = int(np.argmax(err))
    lo, hi = GRID[max(i - 1, 0)], GRID[min(i + 1, len(GRID) - 1)]
    f = lambda a: float(np.abs(wrap_deg(np.degrees(a - measured(np.array([a]))[0]))))  # noqa: E731
    g = (math.sqrt(5) - 1) / 2
    a, b = lo, hi
    for _ in range(60):
        c, d = b - g * (b - a), a + g * (b - a)
        if f(c) > f(d):
            b = d
        else:
            a = c
    return max(float(err[i]), f((a + b) / 2))


def offset_error_deg(offset_pct: float) -> float:
    """Table 2 row 1: Vox = Voy = P % of Vmax."""
    p = offset_pct / 100.0
    return _max_error_deg(lambda a: np.arctan2(np.sin(a) + p, np.cos(a) + p))


def sensitivity_error_deg(delta_s_pct: float) -> float:
    """Table 2 row 2: Vy has (1 + ΔS/S) times Vx's sensitivity."""
    k = 1.0 + delta_s_pct / 100.0
    return _max_error_deg(lambda a: np.arctan2(k * np.sin(a), np.cos(a)))


def nonorthogonality_error_deg(beta_deg: float) -> float:
    """Table 2 row 3: sensors at 90° ± β."""
    b = math.radians(beta_deg)
    return _max_error_deg(lambda a: np.arctan2(np.sin(a + b), np.cos(a)))


def interference_error_deg(interference_pct: float) -> float:
    """Table 2 row 4: hard iron Hix = Hiy = P % of He."""
    return offset_error_deg(interference_pct)


def _quantised_angle(amplitude: float, ex: float, ey: float, a: np.ndarray) -> np.ndarray:
    return np.arctan2(amplitude * np.sin(a) + ey, amplitude * np.cos(a) + ex)


def quantisation_error_deg(adc_bits: int, signal_fs_pct: float) -> float:
    """Worst case of ±½ LSB on both channels, signal amplitude at P % of the ADC's positive full scale."""
    amplitude = signal_fs_pct / 100.0 * (2 ** (adc_bits - 1) - 1)
    worst = 0.0
    for ex in (-0.5, 0.5):
        for ey in (-0.5, 0.5):
            worst = max(worst, _max_error_deg(functools.partial(_quantised_angle, amplitude, ex, ey)))
    return worst


def total_deg(terms: dict[str, float]) -> float:
    """Eq. 16: E_tot = sqrt(E_1^2 + ... + E_n^2), the worst-case tilt term excluded."""
    return math.sqrt(sum(v * v for k, v in terms.items() if k != "tilt_worst"))


def budget(*, offset_pct: float | None = None, ds_pct: float | None = None, beta_deg: float | None = None,
           interference_pct: float | None = None, declination_error_deg: float | None = None,
           tilt_deg: float | None = None, inclination_deg: float | None = None, adc_bits: int | None = None,
           signal_fs_pct: float | None = None) -> dict:
    """``{"terms": {...}, "total_deg": T}`` with a term for each source given."""
    terms: dict[str, float] = {}
    if offset_pct is not None:
        terms["offset"] = offset_error_deg(offset_pct)
    if ds_pct is not None:
        terms["sensitivity"] = sensitivity_error_deg(ds_pct)
    if beta_deg is not None:
        terms["nonorthogonality"] = nonorthogonality_error_deg(beta_deg)
    if interference_pct is not None:
        terms["interference"] = interference_error_deg(interference_pct)
    if declination_error_deg is not None:
        terms["declination"] = abs(float(declination_error_deg))
    if (tilt_deg is None) != (inclination_deg is None):
        raise ValueError("the tilt term needs both the tilt and the inclination")
    if tilt_deg is not None and inclination_deg is not None:
        terms["tilt"] = abs(float(tilt_error_eq14_deg(tilt_deg, inclination_deg)))
        terms["tilt_worst"] = tilt_error_worst_deg(tilt_deg, inclination_deg)
    if (adc_bits is None) != (signal_fs_pct is None):
        raise ValueError("the quantisation term needs both the ADC bits and the signal's share of full scale")
    if adc_bits is not None and signal_fs_pct is not None:
        terms["quantisation"] = quantisation_error_deg(adc_bits, signal_fs_pct)
    return {"terms": terms, "total_deg": total_deg(terms)}
