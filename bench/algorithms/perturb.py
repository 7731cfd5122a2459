"""The perturbation matrix: what real captures go through, applied to a good capture (pure numpy).

A bench engineer's question about a calibration tool is not "does it fit clean data" but
"what does it do with the capture I actually made". Each case below takes a good capture
and its clean fit (the reference: centre, strength, corrected directions) and returns the
capture a user could have made instead; :func:`judge_case` says whether a fit of it is
acceptable: accepted with the hard iron within ``HARD_IRON_BOUND`` of the field of the
clean fit and the clean readings, corrected by it, spreading within ``SPREAD_BOUND`` of
the clean fit's spread (or ``SPREAD_FLOOR`` of the field, for noise-limited simulated data);
or refused naming the cause the case calls for.

Used by ``tests/bench/test_robustness.py`` (fixed seeds) and ``benchmarks/robustness.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bench.algorithms.fit import Cause, FitRefused, FitResult, magnitude_spread

HARD_IRON_BOUND = 0.01  # |offset - clean offset| / clean field strength
SPREAD_BOUND = 0.10  # the clean readings' magnitude spread under the fit, relative to the clean fit's
# ...or this much of the field in absolute terms, whichever is larger: a simulated turn's clean spread is
# the sensor noise (about 0.02 % of the field), and a fit from n readings of p parameters spreads about
# sqrt(1 + p / n) times that by statistics alone (a 30-point ellipse: up to 1.2x, i.e. +0.004 % of the field)
SPREAD_FLOOR = 0.0005


@dataclass(frozen=True)
class Reference:
    """The clean capture and its fit: the truth a perturbed copy is judged against."""

    m: np.ndarray  # the clean readings (n, dims)
    center: np.ndarray
    strength: float
    directions: np.ndarray  # unit corrected directions of the clean readings (n, dims)
    spread: float  # magnitude_spread of the clean readings under the clean fit
    headings: np.ndarray | None = None  # known angles, when the capture has them

    @classmethod
    def from_fit(cls, m: np.ndarray, fit: FitResult, headings: np.ndarray | None = None) -> Reference:
        c = fit.apply(m)
        u = c / np.linalg.norm(c, axis=1, keepdims=True)
        return cls(np.asarray(m, dtype=float), np.array(fit.offset), fit.field_strength, u, magnitude_spread(c),
                   None if headings is None else np.asarray(headings, dtype=float))


@dataclass(frozen=True)
class Case:
    name: str
    must_accept: bool  # the clean capture and the outlier cases must be accepted
    causes: tuple[Cause, ...]  # the causes a refusal of this case may name


@dataclass(frozen=True)
class Perturbed:
    m: np.ndarray
    headings: np.ndarray | None


def _random_unit(rng: np.random.Generator, n: int, dims: int) -> np.ndarray:
    u = rng.normal(size=(n, dims))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def _rows(ref: Reference, keep: np.ndarray) -> Perturbed:
    return Perturbed(ref.m[keep], None if ref.headings is None else ref.headings[keep])


def outliers(ref: Reference, fraction: float, rng: np.random.Generator) -> Perturbed:
    """Rows replaced by readings in random directions at 2.5-4x the field about the fitted centre."""
    m = ref.m.copy()
    n = len(m)
    k = max(1, int(round(fraction * n)))
    idx = rng.choice(n, k, replace=False)
    m[idx] = ref.center + _random_unit(rng, k, m.shape[1]) * rng.uniform(2.5, 4.0, (k, 1)) * ref.strength
    return Perturbed(m, ref.headings)


def zero_rows(ref: Reference, fraction: float, rng: np.random.Generator) -> Perturbed:
    m = ref.m.copy()
    k = max(1, int(round(fraction * len(m))))
    m[rng.choice(len(m), k, replace=False)] = 0.0
    return Perturbed(m, ref.headings)


def cap(ref: Reference, half_angle_deg: float, rng: np.random.Generator) -> Perturbed:
    """Only the readings whose (clean-corrected) direction is within the half angle of a random axis."""
    axis = _random_unit(rng, 1, ref.m.shape[1])[0]
    return _rows(ref, ref.directions @ axis >= math.cos(math.radians(half_angle_deg)))


def arc(ref: Reference, arc_deg: float, rng: np.random.Generator) -> Perturbed:
    """2-D: only the readings whose direction lies in an arc of ``arc_deg`` from a random start."""
    start = rng.uniform(0, 360)
    if ref.headings is not None:
        angle = ref.headings
    else:
        angle = np.degrees(np.arctan2(ref.directions[:, 1], ref.directions[:, 0]))
    return _rows(ref, (angle - start) % 360.0 < arc_deg)


def subset(ref: Reference, count: int, rng: np.random.Generator) -> Perturbed:
    return _rows(ref, np.sort(rng.choice(len(ref.m), min(count, len(ref.m)), replace=False)))


def still_half(ref: Reference, rng: np.random.Generator) -> Perturbed:
    """One reading fills half the rows (a board left lying during the capture)."""
    m = ref.m.copy()
    n = len(m)
    m[rng.choice(n, n // 2, replace=False)] = m[rng.integers(n)]
    return Perturbed(m, ref.headings)


CaseFn = Callable[[Reference, np.random.Generator], Perturbed]

CASES_3D: tuple[tuple[Case, CaseFn], ...] = (
    (Case("clean", True, ()), lambda r, g: Perturbed(r.m, r.headings)),
    (Case("outliers 1 %", True, ()), lambda r, g: outliers(r, 0.01, g)),
    (Case("outliers 5 %", True, ()), lambda r, g: outliers(r, 0.05, g)),
    (Case("zero rows 1 %", False, (Cause.ZERO_ROWS,)), lambda r, g: zero_rows(r, 0.01, g)),
    (Case("hemisphere", False, (Cause.PARTIAL_COVERAGE,)), lambda r, g: cap(r, 90.0, g)),
    (Case("cap +-60 deg", False, (Cause.PARTIAL_COVERAGE,)), lambda r, g: cap(r, 60.0, g)),
    (Case("10 points", False, (Cause.TOO_FEW_POINTS, Cause.PARTIAL_COVERAGE)), lambda r, g: subset(r, 10, g)),
    (Case("30 points", False, (Cause.TOO_FEW_POINTS, Cause.PARTIAL_COVERAGE)), lambda r, g: subset(r, 30, g)),
    (Case("one reading in half the rows", False, (Cause.STILL_BOARD,)), still_half),
)

CASES_2D: tuple[tuple[Case, CaseFn], ...] = (
    (Case("clean", True, ()), lambda r, g: Perturbed(r.m, r.headings)),
    (Case("outliers 1 %", True, ()), lambda r, g: outliers(r, 0.01, g)),
    (Case("outliers 5 %", True, ()), lambda r, g: outliers(r, 0.05, g)),
    (Case("zero rows 1 %", False, (Cause.ZERO_ROWS,)), lambda r, g: zero_rows(r, 0.01, g)),
    (Case("arc 90 deg", False, (Cause.PARTIAL_COVERAGE,)), lambda r, g: arc(r, 90.0, g)),
    (Case("arc 180 deg", False, (Cause.PARTIAL_COVERAGE,)), lambda r, g: arc(r, 180.0, g)),
    (Case("arc 270 deg", False, (Cause.PARTIAL_COVERAGE,)), lambda r, g: arc(r, 270.0, g)),
    (Case("10 points", False, (Cause.TOO_FEW_POINTS, Cause.PARTIAL_COVERAGE)), lambda r, g: subset(r, 10, g)),
    (Case("30 points", False, (Cause.TOO_FEW_POINTS, Cause.PARTIAL_COVERAGE)), lambda r, g: subset(r, 30, g)),
    (Case("one reading in half the rows", False, (Cause.STILL_BOARD,)), still_half),
)

WRONG_AXIS_CASE = Case("turn on the wrong axis pair", False, (Cause.TURN_NOT_IN_PLANE,))


@dataclass(frozen=True)
class Verdict:
    case: str
    ok: bool
    accepted: bool
    cause: str  # the refusal's cause, or ""
    hard_iron_error: float  # |offset - clean offset| / clean strength (nan when refused)
    spread_ratio: float  # clean readings' spread under this fit / under the clean fit (nan when refused)
    n_excluded: int
    why: str  # what is wrong when not ok

    def as_dict(self) -> dict:
        return {"case": self.case, "ok": self.ok, "accepted": self.accepted, "cause": self.cause,
                "hard_iron_error": self.hard_iron_error, "spread_ratio": self.spread_ratio,
                "n_excluded": self.n_excluded, "why": self.why}


def judge_case(case: Case, ref: Reference, fit: Callable[[], FitResult]) -> Verdict:
    """Run ``fit`` on the perturbed capture and judge the outcome against the reference."""
    try:
        result = fit()
    except FitRefused as exc:
        ok = not case.must_accept and Cause(exc.cause) in case.causes
        why = "" if ok else (f"refused ({exc.cause}) but must be accepted" if case.must_accept else
                             f"refused naming {exc.cause}, expected one of {[c.value for c in case.causes]}")
        return Verdict(case.name, ok, False, exc.cause, math.nan, math.nan, len(exc.excluded), why)
    error = float(np.linalg.norm(np.array(result.offset) - ref.center[:result.dims]) / ref.strength)
    spread = magnitude_spread(result.apply(ref.m[:, :result.dims]))
    ratio = spread / ref.spread if ref.spread > 0 else math.inf
    problems = []
    if error >= HARD_IRON_BOUND:
        problems.append(f"hard iron off by {error:.2%} of the field")
    if spread > max((1.0 + SPREAD_BOUND) * ref.spread, ref.spread + SPREAD_FLOOR):
        problems.append(f"clean spread {ratio:.3f}x the clean fit's ({spread:.3%} of the field)")
    return Verdict(case.name, not problems, True, "", error, ratio, result.n_excluded, "; ".join(problems))
