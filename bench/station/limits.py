"""Production limits: per measurement low/high with marginal bands, versioned, from TOML."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.algorithms.fit_limits import DEFAULT_LIMITS as DEFAULT_FIT_LIMITS
from bench.algorithms.fit_limits import FitLimits, FitLimitsError, fit_limits_from_table
from bench.station.measurements import NAMES
from bench.station.outcome import Judgement, Verdict

__all__ = ["DEFAULT_LIMITS_FILE", "MEASUREMENTS", "Judgement", "Limit", "Limits", "LimitsError", "Verdict",
           "load_limits"]

DEFAULT_LIMITS_FILE = Path(__file__).with_name("limits_data") / "default.toml"


class LimitsError(ValueError):
    """A limits file that cannot be used: names the file, the measurement and the field."""


# Every measurement the station makes (bench/station/measurements.py). A limit for any other name could
# never apply, so a limits file naming one (a typing error, a measurement of another tool) is refused.
MEASUREMENTS: tuple[str, ...] = NAMES


@dataclass(frozen=True)
class Limit:
    name: str
    low: float | None = None
    high: float | None = None
    marginal: float = 0.0
    unit: str = ""

    def judge(self, value: float) -> Judgement:
        if not math.isfinite(value):
            return Judgement.FAIL
        if (self.low is not None and value < self.low) or (self.high is not None and value > self.high):
            return Judgement.FAIL
        if self.marginal and ((self.low is not None and value < self.low + self.marginal) or
                              (self.high is not None and value > self.high - self.marginal)):
            return Judgement.MARGINAL
        return Judgement.PASS

    def describe(self) -> str:
        if self.low is not None and self.high is not None:
            return f"{self.low:g}..{self.high:g} {self.unit}".strip()
        if self.low is not None:
            return f">= {self.low:g} {self.unit}".strip()
        return f"<= {self.high:g} {self.unit}".strip()


@dataclass(frozen=True)
class Limits:
    version: str
    limits: dict[str, Limit]
    source: str
    fit: FitLimits = DEFAULT_FIT_LIMITS  # the fit's gates: the file's [fit] table over the defaults

    def get(self, name: str) -> Limit | None:
        return self.limits.get(name)


def _read_toml(path: Path) -> dict[str, Any]:
    where = str(path)
    from bench.common.inputs import InputError, InputKind, read_input_text
    try:
        return tomllib.loads(read_input_text(path, f"limits {where}", InputKind.LIMITS))
    except InputError as exc:
        raise LimitsError(str(exc)) from None
    except tomllib.TOMLDecodeError as exc:
        raise LimitsError(f"limits {where}: not valid TOML: {exc}") from None


def _check_name(name: str, known: tuple[str, ...], where: str) -> None:
    if name in known:
        return
    import difflib
    near = difflib.get_close_matches(name, known, n=1)
    hint = f"did you mean {near[0]!r}?" if near else "known: " + ", ".join(known)
    raise LimitsError(f"limits {where}: limits.{name}: no such measurement, so this limit could never apply ({hint})")


def _bounds(name: str, spec: dict[str, Any], where: str) -> dict[str, float]:
    """low, high and marginal of one limit, each a finite number, low <= high, marginal >= 0."""
    values: dict[str, float] = {}
    for key in ("low", "high", "marginal"):
        if key in spec:
            v = spec[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise LimitsError(f"limits {where}: limits.{name}.{key} = {v!r} is not a finite number")
            values[key] = float(v)
    if "low" not in values and "high" not in values:
        raise LimitsError(f"limits {where}: limits.{name} needs low, high or both")
    if "low" in values and "high" in values and values["low"] > values["high"]:
        raise LimitsError(f"limits {where}: limits.{name}: low {values['low']:g} is above high {values['high']:g}")
    if values.get("marginal", 0.0) < 0:
        raise LimitsError(f"limits {where}: limits.{name}.marginal must not be negative")
    return values


def _limit(name: str, spec: Any, where: str) -> Limit:
    if not isinstance(spec, dict):
        raise LimitsError(f"limits {where}: limits.{name} must be a table with low/high")
    unknown = sorted(set(spec) - {"low", "high", "marginal", "unit"})
    if unknown:
        raise LimitsError(f"limits {where}: limits.{name}: unknown key {unknown[0]!r} "
                          f"(expected low, high, marginal, unit)")
    values = _bounds(name, spec, where)
    unit = spec.get("unit", "")
    if not isinstance(unit, str):
        raise LimitsError(f"limits {where}: limits.{name}.unit must be text")
    return Limit(name, values.get("low"), values.get("high"), values.get("marginal", 0.0), unit)


def load_limits(path: str | Path | None = None, known: tuple[str, ...] = MEASUREMENTS) -> Limits:
    """Read a limits file; every name must be one of ``known`` (the station's measurements).

    Raises LimitsError naming the file, the limit and what would be right.
    """
    path = Path(path) if path else DEFAULT_LIMITS_FILE
    where = str(path)
    data = _read_toml(path)
    version = data.get("version")
    if not isinstance(version, str) or not version.strip():
        raise LimitsError(f"limits {where}: needs a version = \"...\" string, recorded with every result")
    table = data.get("limits")
    if not isinstance(table, dict) or not table:
        raise LimitsError(f"limits {where}: needs a [limits.NAME] table per measurement")
    unknown_top = sorted(set(data) - {"version", "limits", "fit"})
    if unknown_top:
        raise LimitsError(f"limits {where}: unknown key {unknown_top[0]!r} (expected version, [limits.*] and "
                          f"[fit])")
    out: dict[str, Limit] = {}
    for name, spec in table.items():
        _check_name(name, known, where)
        out[name] = _limit(name, spec, where)
    try:
        fit = fit_limits_from_table(data["fit"], f"limits {where}") if "fit" in data else DEFAULT_FIT_LIMITS
    except FitLimitsError as exc:
        raise LimitsError(str(exc)) from None
    return Limits(version.strip(), out, where, fit)
