"""Signal conditioning in software: offset cancellation by flipping (AN00022 §5.2).

Pure numpy functions; they know nothing of boards or links.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from . import kmz52


def flip_signal(set_level: ArrayLike, reset_level: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Signal and offset from the two flip polarities: eq. 4, V = (Vp - Vn)/2, and eq. 5, Vo = (Vp + Vn)/2.

    Works on any matching shapes, in any unit (ADC codes, volts, mV/V).
    """
    vp = np.asarray(set_level, dtype=float)
    vn = np.asarray(reset_level, dtype=float)
    return (vp - vn) / 2.0, (vp + vn) / 2.0


def bridge_to_field_a_per_m(bridge_mv_per_v: ArrayLike,
                            sensitivity_mv_per_v_per_ka_per_m: float = kmz52.SENSITIVITY_MV_PER_V_PER_KA_PER_M
                            ) -> np.ndarray:
    """Field in A/m from an offset-free bridge signal in mV/V (open loop, note eq. 10)."""
    return np.asarray(bridge_mv_per_v, dtype=float) / sensitivity_mv_per_v_per_ka_per_m * 1000.0
