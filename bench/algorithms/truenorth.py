"""True north (AN00022 §8): declination by hand, by pointing at true north, or from WMM2025.

Declination λ is east-positive; true heading = magnetic heading + λ. A board pointed at
true north reads the magnetic heading of true north, which is -λ: so λ = -reading,
wrapped to ±180°.
"""

from __future__ import annotations

import datetime as _dt
import math
import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from bench.algorithms.direction import wrap_deg

CAUTION_NT = 6000.0  # WMM: horizontal intensity below this is the caution zone
BLACKOUT_NT = 2000.0  # and below this the blackout zone


def true_heading_deg(magnetic_heading_deg: ArrayLike, declination_deg: float) -> np.ndarray:
    return (np.asarray(magnetic_heading_deg, dtype=float) + declination_deg) % 360.0


def declination_from_true_north_reading(readings_deg: ArrayLike) -> float:
    """λ from readings taken with the board pointed at true north (circular mean, then -reading)."""
    r = np.radians(np.atleast_1d(np.asarray(readings_deg, dtype=float)))
    mean = math.degrees(math.atan2(np.mean(np.sin(r)), np.mean(np.cos(r))))
    return float(wrap_deg(-mean))


def decimal_year(text: str | float | None) -> float:
    """'YYYY-MM-DD', a decimal year ('2026.5') or None (today) as a decimal year."""
    if text is None:
        day = _dt.date.today()
    elif isinstance(text, (int, float)):
        return float(text)
    elif re.fullmatch(r"\d{4}(\.\d+)?", text.strip()):
        return float(text)
    else:
        try:
            day = _dt.date.fromisoformat(text.strip())
        except ValueError:
            raise ValueError(f"date {text!r}: give YYYY-MM-DD or a decimal year such as 2026.5") from None
    start = _dt.date(day.year, 1, 1)
    length = (_dt.date(day.year + 1, 1, 1) - start).days
    return day.year + (day - start).days / length


@dataclass(frozen=True)
class MagneticField:
    declination_deg: float
    inclination_deg: float
    total_intensity_nt: float
    horizontal_intensity_nt: float
    north_nt: float
    east_nt: float
    down_nt: float
    decimal_year: float
    model: str
    warning: str | None

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def wmm_field(lat_deg: float, lon_deg: float, alt_km: float = 0.0, date: str | float | None = None) -> MagneticField:
    """WMM2025 through pygeomag, which ships the coefficients: no network at run time."""
    if not -90.0 <= lat_deg <= 90.0:
        raise ValueError(f"latitude {lat_deg} outside -90..90")
    if not -180.0 <= lon_deg <= 360.0:
        raise ValueError(f"longitude {lon_deg} outside -180..180")
    if not -1.0 <= alt_km <= 850.0:
        raise ValueError(f"altitude {alt_km} km outside the model's -1..850 km")
    year = decimal_year(date)
    if not 2025.0 <= year < 2030.0:
        raise ValueError(f"date {year:.3f} is outside WMM2025's life span 2025.0..2030.0")
    from pygeomag import GeoMag
    model = GeoMag(coefficients_file="wmm/WMM_2025.COF")
    lon = lon_deg - 360.0 if lon_deg > 180.0 else lon_deg
    r = model.calculate(glat=lat_deg, glon=lon, alt=alt_km, time=year)
    warning = None
    if r.h < BLACKOUT_NT:
        warning = (f"blackout zone: horizontal intensity {r.h:.0f} nT < {BLACKOUT_NT:.0f} nT; the declination is "
                   f"unreliable and a compass should not be trusted here")
    elif r.h < CAUTION_NT:
        warning = (f"caution zone: horizontal intensity {r.h:.0f} nT < {CAUTION_NT:.0f} nT; compass accuracy "
                   f"may be degraded")
    return MagneticField(float(r.d), float(r.i), float(r.f), float(r.h), float(r.x), float(r.y), float(r.z), year,
                         "WMM2025", warning)
