"""Direction determination (AN00022 §6): 8-segment compass, high-resolution azimuth, CORDIC.

Headings are clockwise from north in degrees, 0 <= ψ < 360, for signals in this project's
sign: a level board reads Vx = H cos ψ, Vy = -H sin ψ (the note's eq. 11 convention).
"""

from __future__ import annotations

import enum
import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # numpy.typing costs a fresh process 2 ms; it is for the annotations only
    from numpy.typing import ArrayLike

SIN_22_5 = math.sin(math.radians(22.5))


def wrap_deg(angle_deg: ArrayLike) -> np.ndarray:
    """An angle or a difference of angles into -180 <= a < 180 degrees (elementwise; 0-d for a scalar)."""
    return (np.asarray(angle_deg, dtype=float) + 180.0) % 360.0 - 180.0


class Segment(enum.IntEnum):
    """The eight cardinal and intermediate points, numbered clockwise from north."""

    N = 0
    NE = 1
    E = 2
    SE = 3
    S = 4
    SW = 5
    W = 6
    NW = 7


def heading_deg(vx: ArrayLike, vy: ArrayLike) -> np.ndarray:
    """Eq. 11, vectorised: azimuth clockwise from north for every quadrant and Vx = 0.

    Equivalent to the note's case table: Vx = 0, Vy > 0 gives 270°; Vx = 0, Vy < 0 gives 90°;
    Vx > 0, Vy > 0 gives 360° - atan(Vy/Vx); Vx > 0, Vy < 0 gives -atan(Vy/Vx);
    Vx < 0 gives 180° - atan(Vy/Vx). Vx = Vy = 0 has no direction and gives NaN.
    """
    x = np.asarray(vx, dtype=float)
    y = np.asarray(vy, dtype=float)
    out = np.degrees(np.arctan2(-y, x)) % 360.0
    out = np.where(out >= 360.0, 0.0, out)  # -0.0 and rounding just below 0
    return np.where((x == 0) & (y == 0), np.nan, out)


def segment(vx: float, vy: float, amplitude: float | None = None) -> Segment:
    """§6.1, Figure 18: the nearest of eight points by comparing with ±sin 22.5°, no arctangent.

    The signals are normalised by ``amplitude`` (the rotation's Vmax); by default by
    the vector's own length. North-ness is Vx/Vmax, east-ness -Vy/Vmax in this sign.
    """
    norm = amplitude if amplitude is not None else math.hypot(vx, vy)
    if not norm > 0:
        raise ValueError("no signal: a segment needs a non-zero field")
    north, east = vx / norm, -vy / norm
    n, s = north > SIN_22_5, north < -SIN_22_5
    e, w = east > SIN_22_5, east < -SIN_22_5
    if n:
        return Segment.NE if e else Segment.NW if w else Segment.N
    if s:
        return Segment.SE if e else Segment.SW if w else Segment.S
    return Segment.E if e else Segment.W if w else (Segment.N if north >= 0 else Segment.S)


def segment_of_heading(heading: float) -> Segment:
    return Segment(int(((heading % 360.0) + 22.5) // 45.0) % 8)


# --- CORDIC arctangent in integer arithmetic --------------------------------------------------

CORDIC_ITERATIONS = 16
ANGLE_ONE_DEG = 1 << 16  # angles in Q16.16 degrees
CORDIC_TABLE = tuple(int(round(math.degrees(math.atan(2.0 ** -i)) * ANGLE_ONE_DEG))
                     for i in range(CORDIC_ITERATIONS))
_INT32_MAX = (1 << 31) - 1


def cordic_atan2_q16(y: int, x: int, iterations: int = CORDIC_ITERATIONS) -> int:
    """atan2(y, x) in Q16.16 degrees (-180..180], with shifts, adds and a table only.

    As a microcontroller runs it: the inputs are first normalised by shifts so the larger
    magnitude lies in [2^28, 2^29) (the CORDIC gain of 1.647 keeps every value inside
    int32), the vector is folded into the right half-plane, and each iteration rotates it
    towards y = 0 by ±atan(2^-i), accumulating the angle.
    """
    x, y = int(x), int(y)
    if x == 0 and y == 0:
        return 0
    big = max(abs(x), abs(y))
    while big >= 1 << 29:
        x >>= 1
        y >>= 1
        big >>= 1
    while big < 1 << 28:
        x <<= 1
        y <<= 1
        big <<= 1
    angle = 0
    if x < 0:  # fold by 180 degrees
        x, y = -x, -y
        angle = 180 * ANGLE_ONE_DEG if y <= 0 else -180 * ANGLE_ONE_DEG
        # after the fold, y's sign decides which way round we came
    for i in range(iterations):
        if y > 0:
            x, y = x + (y >> i), y - (x >> i)
            angle += CORDIC_TABLE[i]
        else:
            x, y = x - (y >> i), y + (x >> i)
            angle -= CORDIC_TABLE[i]
        assert abs(x) <= _INT32_MAX and abs(y) <= _INT32_MAX
    if angle > 180 * ANGLE_ONE_DEG:
        angle -= 360 * ANGLE_ONE_DEG
    elif angle <= -180 * ANGLE_ONE_DEG:
        angle += 360 * ANGLE_ONE_DEG
    return angle


def cordic_heading_deg(vx: int, vy: int) -> float:
    """Eq. 11 through the integer CORDIC: heading = atan2(-Vy, Vx), 0..360."""
    q16 = cordic_atan2_q16(-int(vy), int(vx))
    return (q16 / ANGLE_ONE_DEG) % 360.0
