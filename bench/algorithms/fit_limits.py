"""The fit's gates (FitLimits), their defaults and what each means: one table, light (no numpy), so that the
command line's help and a limits file's [fit] table name them without loading the fit.

bench.algorithms.fit uses and re-exports every name here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from firmware_protocol import precompiled

_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass(frozen=True)
class FitLimits:
    min_points_2d: int = 12
    min_points_3d: int = 80
    min_coverage_2d: float = 0.8  # of the circle outside the largest gap between directions
    min_coverage_3d: float = 0.8  # of the 32 equal-area cells of the unit sphere holding a direction
    max_direction_imbalance: float = 0.35  # |mean unit direction|: 0 balanced, 0.5 a hemisphere, 1 one direction
    max_flagged_fraction: float = 0.1
    max_zero_fraction: float = 0.1
    max_outlier_fraction: float = 0.2
    max_still_fraction: float = 0.25  # of the readings in one spot (within 2 % of the field)
    outlier_sigmas: float = 5.0  # robust (MAD) sigmas off the fit that make a reading an outlier
    min_sigma_relative: float = 1e-3  # the robust sigma is never taken below this (noise-free data)
    max_residual_rms: float = 0.05  # RMS of (|corrected| - strength) / strength over the kept readings
    max_heading_residual_deg: float = 2.0  # reference angle: RMS of corrected heading - known angle
    min_in_plane_fraction: float = 0.9  # reference angle with z: share of the turning field in x, y
    min_turn_flatness_2d: float = 0.05  # 2-D: sqrt(smaller / larger scatter eigenvalue); a line is 0
    max_field_deviation: float = 0.15  # |found - expected| / expected
    min_reference_points: int = 10
    min_direction_spread_3d: float = 0.2  # 3 x smallest eigenvalue of the directions' scatter (sphere: 1)
    max_axis_ratio: float = 2.0  # longest / shortest axis of the fitted ellipse or ellipsoid
    min_rail_fraction: float = 0.01  # rows sharing one extreme value of an axis from which it is a rail (and 5)
    max_saturated_fraction: float = 0.2  # rows at a rail (excluded) beyond which the capture is refused
    max_drift_fraction: float = 0.02  # the offset's walk over the capture, as a fraction of the field
    fit_drift: bool = True  # beyond max_drift_fraction: fit a linear drift (the middle's offset), else refuse
    max_dead_axis_spread: float = 0.02  # an axis's spread / the others' below which it is dead (they tumbled)


# what each FitLimits field is, for the command line's options and a limits file's [fit] table
LIMIT_HELP = {
    "min_points_2d": "fewest readings a level turn needs",
    "min_points_3d": "fewest readings a tumble needs",
    "min_coverage_2d": "share of the circle a turn must cover (outside its largest gap)",
    "min_coverage_3d": "share of the sphere's 32 equal-area cells a tumble must visit",
    "max_direction_imbalance": "|mean unit direction| allowed (0 balanced, 0.5 a hemisphere)",
    "max_flagged_fraction": "share of flagged or non-finite rows allowed",
    "max_zero_fraction": "share of all-zero rows (failed reads) allowed",
    "max_outlier_fraction": "share of outliers allowed",
    "max_still_fraction": "share of readings in one spot (a board lying still) allowed",
    "outlier_sigmas": "robust sigmas off the fit that make a reading an outlier",
    "min_sigma_relative": "floor of the robust sigma, relative to the field",
    "max_residual_rms": "RMS of (|corrected| - field) / field allowed",
    "max_heading_residual_deg": "RMS heading error against known angles allowed, degrees",
    "min_in_plane_fraction": "share of a known-angle turn's field in x, y",
    "min_turn_flatness_2d": "a 2-D turn's smaller / larger scatter, square-rooted",
    "max_field_deviation": "|found - expected| / expected field allowed",
    "min_reference_points": "fewest readings at a reference heading",
    "min_direction_spread_3d": "3 x the smallest eigenvalue of a tumble's directions' scatter",
    "max_axis_ratio": "longest / shortest axis of the fitted ellipse or ellipsoid allowed (a KMZ52 board: 2)",
    "min_rail_fraction": "share of rows at one identical extreme value of an axis that makes it a rail",
    "max_saturated_fraction": "share of rows at a rail (excluded) allowed",
    "max_drift_fraction": "walk of the offset over the capture allowed, as a fraction of the field",
    "fit_drift": ("beyond max_drift_fraction, fit a linear drift (the record holds the capture's middle offset) "
                  "rather than refuse the capture"),
    "max_dead_axis_spread": "an axis's spread / the other axes' below which it is dead",
}


class FitLimitsError(ValueError):
    """A [fit] table that cannot be used: names the key and what would be right."""


def fit_limits_from_table(table: object, where: str, base: FitLimits | None = None) -> FitLimits:
    """FitLimits from a TOML ``[fit]`` table (keys: FitLimits' field names); every key checked."""
    if not isinstance(table, dict):
        raise FitLimitsError(f"{where}: [fit] must be a table of gate = value")
    base = base or FitLimits()
    changes: dict[str, object] = {}
    for key, value in table.items():
        name = str(key).replace("-", "_")
        if name not in LIMIT_HELP:
            import difflib
            near = difflib.get_close_matches(name, list(LIMIT_HELP), n=1)
            raise FitLimitsError(f"{where}: fit.{key}: no such gate ("
                                 + (f"did you mean {near[0]!r}?" if near else "known: " + ", ".join(LIMIT_HELP))
                                 + ")")
        changes[name] = check_limit(name, value, f"{where}: fit.{key}")
    return replace(base, **changes)  # type: ignore[arg-type]


def check_limit(name: str, value: object, where: str) -> float | int | bool:
    """One gate's value, of its field's type and range (fractions 0..1, counts >= 1, others > 0)."""
    default = getattr(DEFAULT_LIMITS, name)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise FitLimitsError(f"{where} = {value!r}: must be true or false")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise FitLimitsError(f"{where} = {value!r}: must be a finite number")
    if isinstance(default, int):
        if int(value) != value or value < 1:
            raise FitLimitsError(f"{where} = {value!r}: must be a whole number of 1 or more")
        return int(value)
    fraction = "fraction" in name or "coverage" in name or name in ("max_direction_imbalance",
                                                                     "max_residual_rms", "max_field_deviation")
    if fraction and not 0 <= value <= 1:
        raise FitLimitsError(f"{where} = {value!r}: a fraction, within 0..1")
    if not value > 0 and not fraction:
        raise FitLimitsError(f"{where} = {value!r}: must be positive")
    if name == "max_axis_ratio" and value < 1:
        raise FitLimitsError(f"{where} = {value!r}: an axis ratio is 1 or more")
    return float(value)


def moved_limits(limits: FitLimits) -> dict[str, dict[str, float | int | bool]]:
    """The gates that differ from the defaults: {name: {"value", "default"}} (the record notes them)."""
    return {name: {"value": getattr(limits, name), "default": getattr(DEFAULT_LIMITS, name)}
            for name in LIMIT_HELP if getattr(limits, name) != getattr(DEFAULT_LIMITS, name)}


DEFAULT_LIMITS = FitLimits()


_DATACLASS_CODE.close()  # the last dataclass of this module is made
