"""Electro-magnetic feedback (AN00022 §5.3, §5.5.6-7): a discrete PI controller per axis.

The controller drives the compensation current until the flipped bridge signal is zero;
then the external field is the coil's field factor times the current, with the sign
that cancels it (eq. 9): H = -k · I (+ the small residual the loop left). Pure: it is
told the residual and answers with the next current; the loop over a board lives in
bench.procedures.measure.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PIController:
    """Velocity-form PI: u_k = u_(k-1) - kp (e_k - e_(k-1)) - ki e_k, with u in mA and e in A/m.

    ``ki`` is in mA per A/m of residual; 0.8 / k_coil converges geometrically even when
    the loop gain is 30 % off (factor |1 - 0.8 g| < 0.5 for g in 0.7..1.3).
    """

    ki_ma_per_a_per_m: float
    kp_ma_per_a_per_m: float = 0.0
    limit_ma: float = float("inf")
    current_ma: float = 0.0
    _last_error: float | None = None
    saturated: bool = False

    def update(self, residual_a_per_m: float) -> float:
        delta = -self.ki_ma_per_a_per_m * residual_a_per_m
        if self._last_error is not None:
            delta -= self.kp_ma_per_a_per_m * (residual_a_per_m - self._last_error)
        self._last_error = residual_a_per_m
        wanted = self.current_ma + delta
        self.saturated = abs(wanted) > self.limit_ma
        self.current_ma = max(-self.limit_ma, min(self.limit_ma, wanted))  # anti-windup: clamp the state
        return self.current_ma


def field_from_feedback_a_per_m(current_ma: float, coil_field_factor_a_per_m_per_ma: float,
                                residual_a_per_m: float = 0.0) -> float:
    """Eq. 9 in field units: the external field the coil is cancelling, plus what is left."""
    return -coil_field_factor_a_per_m_per_ma * current_ma + residual_a_per_m
