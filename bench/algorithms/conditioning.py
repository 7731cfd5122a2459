"""Signal conditioning in software (AN00022 §5): flipping, offset refresh, ΔS and β correction.

Pure numpy functions over arrays of levels; they know nothing of boards or links.

Sign convention. The note writes its formulas for Vy = +H sin α. This project's board
frame (x forward, y right, heading ψ clockwise) gives a level board
Vx = Vmax cos ψ and, with the y sensor rotated by β from +y towards +x,
Vy = -Vmax sin(ψ - β). Eq. 8 rewritten for that sign is derived in
:func:`correct_nonorthogonality`; it happens to keep the note's printed form, with β
meaning the rotation of the y axis towards +x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from bench.algorithms import kmz52
from bench.algorithms.direction import wrap_deg


def flip_signal(set_level: ArrayLike, reset_level: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Signal and offset from the two flip polarities: eq. 4, V = (Vp - Vn)/2, and eq. 5, Vo = (Vp + Vn)/2.

    Works on any matching shapes, in any unit (ADC codes, volts, mV/V).
    """
    vp = np.asarray(set_level, dtype=float)
    vn = np.asarray(reset_level, dtype=float)
    return (vp - vn) / 2.0, (vp + vn) / 2.0


def refresh_signal(set_level: ArrayLike, stored_offset: ArrayLike) -> np.ndarray:
    """Offset refresh mode, eq. 6: V = Vp - Vo with Vo stored from the last flip pair."""
    return np.asarray(set_level, dtype=float) - np.asarray(stored_offset, dtype=float)


def bridge_to_field_a_per_m(bridge_mv_per_v: ArrayLike,
                            sensitivity_mv_per_v_per_ka_per_m: float = kmz52.SENSITIVITY_MV_PER_V_PER_KA_PER_M
                            ) -> np.ndarray:
    """Field in A/m from an offset-free bridge signal in mV/V: open loop, the inverse of eq. 10."""
    return np.asarray(bridge_mv_per_v, dtype=float) / sensitivity_mv_per_v_per_ka_per_m * 1000.0


# --- sensitivity difference (eq. 7) -----------------------------------------------------------

def peak_to_peak(values: ArrayLike) -> float:
    v = np.asarray(values, dtype=float)
    return float(v.max() - v.min())


def sensitivity_ratio_from_rotation(vx: ArrayLike, vy: ArrayLike) -> float:
    """Vx,pp / Vy,pp over a full rotation: the factor of eq. 7 (= S / (S + ΔS))."""
    vy_pp = peak_to_peak(vy)
    if vy_pp <= 0:
        raise ValueError("the y signal does not swing: no rotation in the data")
    return peak_to_peak(vx) / vy_pp


def correct_sensitivity(vy: ArrayLike, ratio: float) -> np.ndarray:
    """Eq. 7: Vy,corrected = Vy,measured · Vx,pp / Vy,pp."""
    return np.asarray(vy, dtype=float) * ratio


# --- non-orthogonality (§5.4, eq. 8) ----------------------------------------------------------

@dataclass(frozen=True)
class RotationFit:
    """First-harmonic description of a full rotation of a level board."""

    offset_x: float
    offset_y: float
    amplitude_x: float
    amplitude_y: float
    beta_deg: float  # y axis rotated by beta from +y towards +x
    residual_rms: float

    @property
    def sensitivity_ratio(self) -> float:
        """amplitude_x / amplitude_y: eq. 7's factor, from fitted amplitudes rather than extremes."""
        return self.amplitude_x / self.amplitude_y


def fit_rotation(vx: ArrayLike, vy: ArrayLike, heading_deg: ArrayLike) -> RotationFit:
    """Offsets, amplitudes and the phase difference β of Vx and Vy over a rotation at known headings.

    Least squares of Vx = ox + A cos ψ + a sin ψ and Vy = oy + c cos ψ + d sin ψ (a turntable's
    headings). The model Vy = oy - B sin(ψ - β) gives c = B sin β and d = -B cos β, so
    β = atan2(c, -d): the phase difference of the two fundamentals minus the nominal 90°. Any
    spacing of headings works. (A rotation without known headings is bench.algorithms.fit's ellipse.)
    """
    x = np.asarray(vx, dtype=float)
    y = np.asarray(vy, dtype=float)
    if x.shape != y.shape or x.ndim != 1 or len(x) < 6:
        raise ValueError("fit_rotation needs two equal 1-D arrays of at least 6 samples")
    psi = np.radians(np.asarray(heading_deg, dtype=float))
    design = np.column_stack([np.ones_like(psi), np.cos(psi), np.sin(psi)])
    (ox, ax, bx), *_ = np.linalg.lstsq(design, x, rcond=None)
    (oy, c, d), *_ = np.linalg.lstsq(design, y, rcond=None)
    amp_x = float(np.hypot(ax, bx))
    amp_y = float(np.hypot(c, d))
    beta = float(np.degrees(np.arctan2(c, -d)))
    # the x phase is taken as the reference: a constant heading error moves both alike
    phase_x = float(np.degrees(np.arctan2(bx, ax)))
    beta -= phase_x
    res = np.concatenate([x - design @ [ox, ax, bx], y - design @ [oy, c, d]])
    return RotationFit(float(ox), float(oy), amp_x, amp_y, float(wrap_deg(beta)), float(np.sqrt(np.mean(res ** 2))))


def correct_nonorthogonality(vx: ArrayLike, vy: ArrayLike, beta_deg: float) -> np.ndarray:
    """Eq. 8 in this project's sign: Vy,corrected = Vy / cos β - Vx · tan β.

    Derivation: Vy = -Vmax sin(ψ - β) = -Vmax (sin ψ cos β - cos ψ sin β) and Vx = Vmax cos ψ,
    so -Vmax sin ψ = (Vy - Vx sin β) / cos β: the corrected Vy of an orthogonal pair.
    """
    beta = np.radians(beta_deg)
    return np.asarray(vy, dtype=float) / np.cos(beta) - np.asarray(vx, dtype=float) * np.tan(beta)
