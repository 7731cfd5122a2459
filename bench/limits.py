"""Production limits: per measurement low/high with marginal bands, versioned, from TOML."""

from __future__ import annotations

import enum
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

DEFAULT_LIMITS_FILE = Path(__file__).with_name("limits") / "default.toml"


class LimitsError(ValueError):
    """A limits file that cannot be used: names the file, the measurement and the field."""


class Verdict(enum.Enum):
    PASS = "PASS"
    MARGINAL = "MARGINAL"  # passes, but within the marginal band of a limit
    FAIL = "FAIL"


@dataclass(frozen=True)
class Limit:
    name: str
    low: float | None = None
    high: float | None = None
    marginal: float = 0.0
    unit: str = ""

    def judge(self, value: float) -> Verdict:
        if not math.isfinite(value):
            return Verdict.FAIL
        if (self.low is not None and value < self.low) or (self.high is not None and value > self.high):
            return Verdict.FAIL
        if self.marginal and ((self.low is not None and value < self.low + self.marginal) or
                              (self.high is not None and value > self.high - self.marginal)):
            return Verdict.MARGINAL
        return Verdict.PASS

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

    def get(self, name: str) -> Limit | None:
        return self.limits.get(name)


def load_limits(path: str | Path | None = None) -> Limits:
    path = Path(path) if path else DEFAULT_LIMITS_FILE
    where = str(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LimitsError(f"limits {where}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LimitsError(f"limits {where}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise LimitsError(f"limits {where}: not valid TOML: {exc}") from None
    version = data.get("version")
    if not isinstance(version, str) or not version.strip():
        raise LimitsError(f"limits {where}: needs a version = \"...\" string, recorded with every result")
    table = data.get("limits")
    if not isinstance(table, dict) or not table:
        raise LimitsError(f"limits {where}: needs a [limits.NAME] table per measurement")
    unknown_top = sorted(set(data) - {"version", "limits"})
    if unknown_top:
        raise LimitsError(f"limits {where}: unknown key {unknown_top[0]!r} (expected version and [limits.*])")
    out: dict[str, Limit] = {}
    for name, spec in table.items():
        if not isinstance(spec, dict):
            raise LimitsError(f"limits {where}: limits.{name} must be a table with low/high")
        unknown = sorted(set(spec) - {"low", "high", "marginal", "unit"})
        if unknown:
            raise LimitsError(f"limits {where}: limits.{name}: unknown key {unknown[0]!r} "
                              f"(expected low, high, marginal, unit)")
        values = {}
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
        unit = spec.get("unit", "")
        if not isinstance(unit, str):
            raise LimitsError(f"limits {where}: limits.{name}.unit must be text")
        out[name] = Limit(name, values.get("low"), values.get("high"), values.get("marginal", 0.0), unit)
    return Limits(version.strip(), out, where)
