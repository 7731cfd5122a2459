"""Calibration against interference (AN00022 §7): every model a pure function over numpy arrays.

Convention for every model: corrected = R @ M @ (m - offset), where ``offset`` is the hard
iron, ``M`` the symmetric soft-iron/sensitivity/non-orthogonality correction scaled so the
corrected field has the magnitude found (``field_strength``, in the input's unit), and
``R`` the rotation a symmetric matrix cannot see (identity unless a model resolves it).
A 2-D model also carries ``heading_offset_deg``, the constant rotation about z.

Every fit reports its residual, coverage, field strength and parameter uncertainty, and
refuses degenerate input with :class:`FitRefused` naming the gate, its value and its
threshold.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from bench.algorithms.direction import heading_deg, wrap_deg
from bench.algorithms.fit_limits import (  # noqa: F401  (the fit's API: FitLimits and its table live there)
    DEFAULT_LIMITS,
    LIMIT_HELP,
    FitLimits,
    FitLimitsError,
    check_limit,
    fit_limits_from_table,
    moved_limits,
)
from firmware_protocol import precompiled

if TYPE_CHECKING:  # numpy.typing costs a fresh process 2 ms; it is for the annotations only
    from numpy.typing import ArrayLike


class Model(enum.IntEnum):
    NONE = 0
    BIDIRECTIONAL = 1
    ELLIPSE = 2
    REFERENCE_ANGLE = 3
    ELLIPSOID = 4
    ELLIPSOID_ALIGNED = 5


class Cause(enum.StrEnum):
    """Why a fit was refused: machine-readable, one per gate (``FitRefused.cause``, ``--json`` ``cause``)."""

    TOO_FEW_POINTS = "too_few_points"
    PARTIAL_COVERAGE = "partial_coverage"
    OUTLIERS = "outliers"
    FLAGGED = "flagged_readings"
    ZERO_ROWS = "zero_rows"
    STILL_BOARD = "still_board"
    TURN_NOT_IN_PLANE = "turn_not_in_plane"
    WRONG_UNIT = "wrong_unit"
    FIELD_FAR_FROM_EXPECTED = "field_far_from_expected"
    RESIDUAL = "residual"
    DISTORTION = "distortion"
    AXES_MIRRORED = "axes_mirrored"
    TOO_FEW_REFERENCE_READINGS = "too_few_reference_readings"
    ANGLES_DISAGREE = "angles_disagree"  # known angles the readings do not follow: a slipped stage, a wrong column
    NOT_ONE_ROTATION = "not_one_rotation"
    SATURATED = "saturated"  # rows at an axis's rail: excluded, and what is left cannot be trusted
    DRIFT = "drift"  # the offset walks over the capture (warm-up, a moving cable or magnet)
    DEAD_AXIS = "dead_axis"  # one axis reads the same (within its noise) in every row: the sensor, not the motion


class Exclusion(enum.StrEnum):
    """Why one reading was kept out of a fit (``FitResult.excluded``)."""

    FLAGGED = "flagged"  # saturated or an unprompted flip, as the board reported it
    NON_FINITE = "non_finite"
    ZERO = "zero_reading"  # every component exactly 0: a failed bus read, not a field
    OUTLIER = "outlier"  # off the fitted ellipse/ellipsoid by more than FitLimits.outlier_sigmas robust sigmas
    SATURATED = "saturated"  # at an axis's rail: one identical extreme value shared by a pile of rows


class FieldKind(enum.StrEnum):
    """Which field an expected strength is: a level turn sees the horizontal one, a tumble the total."""

    HORIZONTAL = "horizontal"
    TOTAL = "total"


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass(frozen=True)
class Gate:
    name: str
    value: float
    threshold: float
    passed: bool
    rule: str  # e.g. ">=" or "<="
    cause: str = ""  # a Cause value: what a failure of this gate means

    def as_dict(self) -> dict:
        return {"name": self.name, "value": self.value, "threshold": self.threshold, "passed": self.passed,
                "rule": self.rule, "cause": self.cause}


class FitRefused(ValueError):
    """The data cannot give a trustworthy calibration; ``gate`` says which check failed, ``cause`` why.

    ``gates`` holds every gate judged up to and including the failing one; ``excluded`` the
    readings kept out so far (index, reason).
    """

    def __init__(self, gate: Gate, hint: str = "", gates: tuple[Gate, ...] = (),
                 excluded: tuple[tuple[int, str], ...] = ()) -> None:
        self.gate = gate
        self.cause = gate.cause
        self.hint = hint
        self.gates = gates or (gate,)
        self.excluded = excluded
        text = (f"fit refused ({gate.cause or 'gate'}): {gate.name} is {gate.value:.4g}, needs {gate.rule} "
                f"{gate.threshold:.4g}" + (f" ({hint})" if hint else ""))
        super().__init__(text)

    def as_dict(self) -> dict:
        return {"refused": True, "cause": self.cause, "message": str(self), "gate": self.gate.as_dict(),
                "gates": [g.as_dict() for g in self.gates], "n_excluded": len(self.excluded),
                "excluded": [{"row": i, "reason": r} for i, r in self.excluded]}


def _moved(limits: FitLimits) -> dict:
    """``{"gates_moved": ...}`` for a result's extra when any gate is not its default, else nothing."""
    moved = moved_limits(limits)
    return {"gates_moved": moved} if moved else {}





@dataclass(frozen=True)
class FitResult:
    model: Model
    offset: tuple[float, ...]
    matrix: tuple[tuple[float, ...], ...]
    rotation: tuple[tuple[float, ...], ...]
    heading_offset_deg: float
    field_strength: float
    residual_rms: float  # RMS of (|corrected| - strength) / strength, over the readings kept
    coverage: float  # the figure the coverage gate judged
    n_points: int  # readings the fit used
    n_excluded: int
    offset_sigma: tuple[float, ...]
    gates: tuple[Gate, ...]
    notes: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict)
    excluded: tuple[tuple[int, str], ...] = ()  # (index into the input, Exclusion value)

    @property
    def dims(self) -> int:
        return len(self.offset)

    def apply(self, m: ArrayLike) -> np.ndarray:
        """Corrected field of readings ``m`` (shape (n, dims) or (dims,))."""
        v = np.asarray(m, dtype=float)
        out = (v - np.array(self.offset)) @ np.array(self.matrix).T @ np.array(self.rotation).T
        return out

    def heading(self, m: ArrayLike) -> np.ndarray:
        """Level heading of 2-D (or the x, y of 3-D) readings, after correction and offset."""
        c = np.atleast_2d(self.apply(m))
        return (heading_deg(c[:, 0], c[:, 1]) + self.heading_offset_deg) % 360.0

    def gate(self, name: str) -> Gate | None:
        return next((g for g in self.gates if g.name == name), None)


# --- gates -------------------------------------------------------------------------------------

class _Judge:
    """Collects gates in order; the first failing one refuses with every gate so far."""

    def __init__(self) -> None:
        self.gates: list[Gate] = []
        self.excluded: tuple[tuple[int, str], ...] = ()

    def _add(self, gate: Gate, hint: str) -> Gate:
        self.gates.append(gate)
        if not gate.passed:
            raise FitRefused(gate, hint, tuple(self.gates), self.excluded)
        return gate

    def at_least(self, name: str, value: float, threshold: float, cause: Cause, hint: str = "") -> Gate:
        return self._add(Gate(name, float(value), float(threshold), bool(value >= threshold), ">=", cause.value),
                         hint)

    def at_most(self, name: str, value: float, threshold: float, cause: Cause, hint: str = "") -> Gate:
        return self._add(Gate(name, float(value), float(threshold), bool(value <= threshold), "<=", cause.value),
                         hint)

    def refuse(self, name: str, value: float, threshold: float, rule: str, cause: Cause, hint: str) -> None:
        self._add(Gate(name, float(value), float(threshold), False, rule, cause.value), hint)


def _median(x: ArrayLike, axis: int | None = None) -> np.ndarray:
    """np.median by np.partition (np.median's NaN check loads numpy.ma: 90 ms in a fresh process)."""
    a = np.asarray(x, dtype=float)
    if axis is None:
        a, axis = a.ravel(), 0
    n = a.shape[axis]
    k = n // 2
    part = np.partition(a, [k - 1, k] if n % 2 == 0 and n > 1 else k, axis=axis)
    upper = np.take(part, k, axis=axis)
    return upper if n % 2 else (upper + np.take(part, k - 1, axis=axis)) / 2.0


def _rows(v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``v[mask]``, without the copy when every row is in (the common case, and 2.4 MB a pass at 100,000)."""
    return v if mask.all() else v[mask]


def _weights(w: ArrayLike | None, n: int) -> np.ndarray:
    if w is None:
        return np.ones(n)
    out = np.asarray(w, dtype=float)
    if out.shape != (n,):
        raise ValueError(f"weights must be one per reading ({n}), not shape {out.shape}")
    if not np.all(np.isfinite(out)) or np.any(out < 0):
        raise ValueError("weights must be finite and not negative")
    return out


_REASONS: tuple[str, ...] = ("",) + tuple(e.value for e in Exclusion)  # code 0: kept


@dataclass
class _Screened:
    v: np.ndarray  # every reading, as given
    w: np.ndarray  # per-reading weight
    code: np.ndarray  # why a reading is out: an index into _REASONS, 0 for none
    judge: _Judge
    field_range: tuple[float, float] | None = None  # a declared range of every axis (the ADC's full scale)
    _columns: tuple[np.ndarray, np.ndarray] | None = None  # (v, v axis by axis), made once for these readings

    def columns(self) -> np.ndarray:
        """The readings axis by axis ((dims, n), each axis one contiguous run), made once per set of readings."""
        if self._columns is None or self._columns[0] is not self.v:
            self._columns = (self.v, np.ascontiguousarray(self.v.T))
        return self._columns[1]

    @property
    def usable(self) -> np.ndarray:
        """Readings with no reason against them and a weight above 0 (a fresh array)."""
        return (self.code == 0) & (self.w > 0)

    def mark(self, indices: np.ndarray, reason: str) -> None:
        """Set ``reason`` against these readings."""
        self.code[np.asarray(indices, dtype=int)] = _REASONS.index(reason)

    def excluded(self) -> tuple[tuple[int, str], ...]:
        out = np.flatnonzero(self.code)
        return tuple(zip(out.tolist(), [_REASONS[c] for c in self.code[out].tolist()], strict=True))


def _screen(m: ArrayLike, dims: int, flags: ArrayLike | None, weights: ArrayLike | None, limits: FitLimits,
            min_points: int) -> _Screened:
    """Flagged, non-finite and all-zero readings out, each with its reason; the gates on what is left."""
    v = np.asarray(m, dtype=float)
    if v.ndim != 2 or v.shape[1] != dims:
        raise ValueError(f"readings must be an (n, {dims}) array, not {v.shape}")
    n = len(v)
    w = _weights(weights, n)
    flagged = np.zeros(n, dtype=bool) if flags is None else np.asarray(flags, dtype=bool)
    if flagged.shape != (n,):
        raise ValueError("one flag per reading")
    # per-row checks only where the whole-array check finds something (a reduction across a row of 2 or 3
    # costs 20 times the whole array's on a large capture)
    finite = np.all(np.isfinite(v), axis=1) if not np.isfinite(v).all() else np.ones(n, dtype=bool)
    zero = finite & np.all(v == 0.0, axis=1) if (v == 0.0).any() else np.zeros(n, dtype=bool)
    code = np.zeros(n, dtype=np.int8)
    code[zero] = _REASONS.index(Exclusion.ZERO.value)
    code[~finite] = _REASONS.index(Exclusion.NON_FINITE.value)
    code[flagged] = _REASONS.index(Exclusion.FLAGGED.value)
    s = _Screened(v, w, code, _Judge())
    s.judge.excluded = s.excluded()
    judge = s.judge
    if n == 0:
        judge.refuse("points", 0, min_points, ">=", Cause.TOO_FEW_POINTS, "the capture holds no readings")
    judge.at_most("flagged fraction", float((flagged | ~finite).mean()), limits.max_flagged_fraction, Cause.FLAGGED,
                  "saturated, unprompted-flip or non-finite samples; capture again away from magnets")
    judge.at_most("zero rows fraction", float(zero.mean()), limits.max_zero_fraction, Cause.ZERO_ROWS,
                  "readings that are exactly 0 in every axis are failed reads, not a field: check the bus or link")
    if s.usable.sum() < dims + 2:
        _points_gate(judge, int(s.usable.sum()), min_points, dims)
    return s


def _points_gate(judge: _Judge, n: int, min_points: int, dims: int, u: np.ndarray | None = None,
                 limits: FitLimits = DEFAULT_LIMITS) -> None:
    """Enough readings; when there are too few and they also crowd to one side (unit directions ``u``),
    the crowding is named first: a few readings on one side are a partial turn, not just a short one."""
    if n < min_points and u is not None and len(u):
        judge.at_most("direction imbalance", _imbalance(u), limits.max_direction_imbalance, Cause.PARTIAL_COVERAGE,
                      "the few readings there are crowd to one side: turn the board all the way round")
    judge.at_least("points", n, min_points, Cause.TOO_FEW_POINTS,
                   "take more readings while turning the board" if dims == 2 else
                   "tumble the board through more attitudes")


def _still_fraction(v: np.ndarray) -> float:
    """The largest share of readings within about 2 % of the field of one spot (a board left lying still)."""
    if len(v) < 2:
        return 1.0
    if len(v) > ROUNDS_SAMPLE:  # evenly through the capture: the share of one spot is the same to a percent
        v = v[np.linspace(0, len(v) - 1, ROUNDS_SAMPLE).astype(int)]
    med = _median(v, axis=0)
    scale = max(float(_median(np.linalg.norm(v - med, axis=1))), float(_median(np.linalg.norm(v, axis=1))))
    if not scale > 0:
        return 1.0
    cell = 0.02 * scale
    best = 0
    mix = np.array([1, 1_000_003, 998_244_353], dtype=np.int64)[: v.shape[1]]  # one key per cell (collisions: rare,
    for shift in (0.0, 0.5):  # and they only ever overstate the fraction)
        keys = np.floor(v / cell + shift).astype(np.int64) @ mix
        _, counts = np.unique(keys, return_counts=True)
        best = max(best, int(counts.max()))
    return best / len(v)


def _circle_coverage(angles_rad: np.ndarray) -> float:
    """Share of the circle outside the largest gap between consecutive directions (1 - gap / 360)."""
    if len(angles_rad) < 2:
        return 0.0
    a = np.sort(np.mod(angles_rad, 2 * np.pi))
    gaps = np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))
    return float(1.0 - gaps.max() / (2 * np.pi))


SPHERE_BANDS, SPHERE_SECTORS = 4, 8  # 32 cells of equal area: bands of equal height in z (Archimedes)


def sphere_cells(u: np.ndarray) -> np.ndarray:
    """The equal-area cell (0..31) of each unit direction."""
    z = np.clip(u[:, 2], -1.0, 1.0)
    band = np.minimum(((z + 1.0) / 2.0 * SPHERE_BANDS).astype(int), SPHERE_BANDS - 1)
    lon = np.mod(np.arctan2(u[:, 1], u[:, 0]), 2 * np.pi)
    sector = np.minimum((lon / (2 * np.pi) * SPHERE_SECTORS).astype(int), SPHERE_SECTORS - 1)
    return band * SPHERE_SECTORS + sector


def _sphere_coverage(u: np.ndarray) -> float:
    cells = SPHERE_BANDS * SPHERE_SECTORS
    if len(u) > ROUNDS_SAMPLE:  # a few thousand directions evenly through the capture that already fill every cell
        few = u[np.linspace(0, len(u) - 1, ROUNDS_SAMPLE).astype(int)]  # give the whole capture's figure exactly
        if np.count_nonzero(np.bincount(sphere_cells(few), minlength=cells)) == cells:
            return 1.0
    return float(np.count_nonzero(np.bincount(sphere_cells(u), minlength=cells)) / cells)


def _unit(d: np.ndarray, norm: np.ndarray | None = None) -> np.ndarray:
    """Each row of ``d`` over its length (``norm``, when the caller has it: one pass over a large capture fewer)."""
    n = (np.sqrt(np.einsum("ij,ij->i", d, d)) if norm is None else norm)[:, None]
    return d / np.where(n > 0, n, 1.0)


def coverage_2d(points: np.ndarray, center: np.ndarray, sectors: int = 24) -> float:
    """Share of the circle about ``center`` outside the largest gap between directions (``sectors`` unused)."""
    return _circle_coverage(np.arctan2(points[:, 1] - center[1], points[:, 0] - center[0]))


def coverage_3d(points: np.ndarray, center: np.ndarray, radius_deg: float = 35.0) -> float:
    """Share of the 32 equal-area cells of the unit sphere holding a direction from ``center``."""
    return _sphere_coverage(_unit(points - center))


def missing_directions(points: np.ndarray, center: np.ndarray, radius_deg: float = 35.0) -> np.ndarray:
    """The centres of the sphere cells no direction from ``center`` falls in yet (for live display)."""
    have = set(sphere_cells(_unit(points - center)).tolist())
    out = []
    for band in range(SPHERE_BANDS):
        z = -1.0 + (band + 0.5) * 2.0 / SPHERE_BANDS
        for sector in range(SPHERE_SECTORS):
            if band * SPHERE_SECTORS + sector in have:
                continue
            lon = (sector + 0.5) * 2 * np.pi / SPHERE_SECTORS
            r = math.sqrt(1 - z * z)
            out.append((r * math.cos(lon), r * math.sin(lon), z))
    return np.array(out).reshape(-1, 3)


def direction_spread(points: np.ndarray, center: np.ndarray) -> float:
    """3 x the smallest eigenvalue of the unit directions' scatter: 1 for a full sphere, 0 for a ring."""
    u = _unit(points - center)
    return float(3.0 * np.min(np.linalg.eigvalsh(u.T @ u / len(u))))


def _imbalance(u: np.ndarray) -> float:
    return float(np.linalg.norm(np.ones(len(u)) @ u / len(u)))  # the mean by one product: see _screen


def _coverage_gates(judge: _Judge, u: np.ndarray, limits: FitLimits) -> float:
    """The coverage and balance of the unit directions ``u``; the coverage figure is the one judged and kept."""
    if u.shape[1] == 2:
        cov = _circle_coverage(np.arctan2(u[:, 1], u[:, 0]))
        judge.at_least("coverage", cov, limits.min_coverage_2d, Cause.PARTIAL_COVERAGE,
                       "turn the board through the missing directions: the readings leave a gap in the circle")
    else:
        cov = _sphere_coverage(u)
        judge.at_least("coverage", cov, limits.min_coverage_3d, Cause.PARTIAL_COVERAGE,
                       "tumble the board so every direction of the sphere is visited (a cap or a hemisphere "
                       "leaves cells empty)")
    judge.at_most("direction imbalance", _imbalance(u), limits.max_direction_imbalance, Cause.PARTIAL_COVERAGE,
                  "the directions crowd to one side: turn the board through the other side as well")
    return cov


def _axis_ratio_gate(judge: _Judge, a: np.ndarray, limits: FitLimits) -> Gate:
    s = np.linalg.svd(a, compute_uv=False)
    return judge.at_most("axis ratio", float(s.max() / s.min()), limits.max_axis_ratio, Cause.DISTORTION,
                         "a distortion this strong is a magnet or steel nearby, a turn not level, or data that is "
                         "not one rotation")


# Field units as multiples of one microtesla (in air: 1 G = 1 Oe = 100 uT = 79.577 A/m)
_UNITS_UT = {"T": 1e6, "mT": 1e3, "uT": 1.0, "nT": 1e-3, "G": 100.0, "mG": 0.1, "Oe": 100.0,
             "A/m": 4e-7 * math.pi * 1e6, "kA/m": 4e-7 * math.pi * 1e9}


def _unit_key(unit: str | None) -> str | None:
    if unit is None:
        return None
    u = unit.strip().replace("µ", "u").replace("μ", "u")
    return next((k for k in _UNITS_UT if k.lower() == u.lower() and (k == u or k not in ("mT", "mG"))), None)


def _unit_mixup(ratio: float, file_unit: str | None = None) -> tuple[float, str, str]:
    """(log error, file unit, expected unit) of the unit pair whose factor best explains found / expected.

    With the file's unit known, only mix-ups of the expected value's unit are considered.
    """
    best = (math.inf, "", "")
    for a, ka in _UNITS_UT.items():
        if file_unit is not None and a != file_unit:
            continue
        for b, kb in _UNITS_UT.items():
            if a == b:
                continue
            err = abs(math.log(ratio / (kb / ka)))  # a reading x in unit a of a field y in unit b: x / y = kb / ka
            if err < best[0]:
                best = (err, a, b)
    return best


MAX_FIELD_RATIO = 3.0  # found / expected beyond this (or below its inverse) is a unit mix-up, not interference


def _check_strength(judge: _Judge, found: float, expected: float | None, kind: FieldKind,
                    limits: FitLimits, unit: str | None = None) -> None:
    if expected is None:
        return
    if not expected > 0 or not math.isfinite(expected):
        raise ValueError("expected field strength must be positive")
    deviation = abs(found - expected) / expected
    name = "field strength deviation"
    if deviation <= limits.max_field_deviation:
        judge.at_most(name, deviation, limits.max_field_deviation, Cause.FIELD_FAR_FROM_EXPECTED)
        return
    ratio = found / expected
    raw = unit is not None and unit.strip().lower() in ("counts", "count", "codes", "lsb", "raw", "")
    err, file_unit, expected_unit = _unit_mixup(ratio, _unit_key(unit))
    if raw or err <= math.log(1 + limits.max_field_deviation) or not 1 / MAX_FIELD_RATIO <= ratio <= MAX_FIELD_RATIO:
        what = ("the readings are raw counts (no unit): give the file's unit (--unit, or '# unit:' in the file) and "
                "the expected field in it" if raw else
                f"nearest unit mix-up: readings in {file_unit}, expected field in {expected_unit}; give the file's "
                "unit (--unit) and the expected field in that unit")
        judge.refuse(name, deviation, limits.max_field_deviation, "<=", Cause.WRONG_UNIT,
                     f"found {found:.4g}, expected {expected:.4g} {kind.value}: a factor of {ratio:.4g}; {what}")
    judge.refuse(name, deviation, limits.max_field_deviation, "<=", Cause.FIELD_FAR_FROM_EXPECTED,
                 f"found {found:.4g}, expected {expected:.4g} {kind.value}: interference (steel or a magnet "
                 f"nearby), the wrong place, or the wrong field kind (--expected-field-kind)")


# --- shared geometry ------------------------------------------------------------------------------

def _sqrtm_spd(q: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(q)
    if np.any(w <= 0):
        raise np.linalg.LinAlgError("matrix is not positive definite")
    return (v * np.sqrt(w)) @ v.T


def _unit_det(a: np.ndarray) -> tuple[np.ndarray, float]:
    """Split A (maps to the unit sphere) into a unit-determinant matrix times 1/strength."""
    n = a.shape[0]
    det = float(np.linalg.det(a))
    strength = det ** (-1.0 / n)
    return a * strength, strength


class _NotAQuadric(Exception):
    """The points give no ellipse/ellipsoid (the caller decides what that means)."""


def _algebraic_quadric(v: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares quadric through the points; (centre, Q) with (m-c)^T Q (m-c) = 1."""
    n = v.shape[1]
    scale = float(np.max(np.abs(v))) or 1.0
    u = v / scale
    cols = []
    pairs = [(i, j) for i in range(n) for j in range(i, n)]
    for i, j in pairs:
        cols.append(u[:, i] * u[:, j] * (1.0 if i == j else 2.0))
    cols += [2.0 * u[:, i] for i in range(n)]
    design = np.column_stack(cols)
    rhs = np.ones(len(u))
    if w is not None:
        sw = np.sqrt(w)
        design, rhs = design * sw[:, None], rhs * sw
    coef, *_ = np.linalg.lstsq(design, rhs, rcond=None)
    q = np.zeros((n, n))
    for k, (i, j) in enumerate(pairs):
        q[i, j] = q[j, i] = coef[k]
    lin = coef[len(pairs):]
    try:
        center = -np.linalg.solve(q, lin)
    except np.linalg.LinAlgError:
        raise _NotAQuadric("singular quadric") from None
    level = float(1.0 + center @ q @ center)  # the quadric's right-hand side, normalised to 1
    q = q / level
    if not np.all(np.isfinite(q)) or np.any(np.linalg.eigvalsh(q) <= 0):
        raise _NotAQuadric("not an ellipse/ellipsoid")
    return center * scale, q / scale ** 2


def _sphere_through(v: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    design = np.column_stack([2 * v, np.ones(len(v))])
    rhs = np.sum(v * v, axis=1)
    if w is not None:
        sw = np.sqrt(w)
        design, rhs = design * sw[:, None], rhs * sw
    coef, *_ = np.linalg.lstsq(design, rhs, rcond=None)
    center = coef[:-1]
    return center, float(math.sqrt(max(coef[-1] + center @ center, 0.0)))


_SEED = 0x4B4D5A52  # the robust starts' own fixed seed (a fit is repeatable, and no caller's seed 0 lines up)


def _scattered_indices(seed: int, count: int, n: int) -> np.ndarray:
    """``count`` indices in 0..n-1 spread like random draws, repeatable from ``seed`` (SplitMix64's mixer: the
    robust start needs no generator's statistics, and numpy.random costs 70 ms to load in a fresh process)."""
    with np.errstate(over="ignore"):
        x = (np.arange(1, count + 1, dtype=np.uint64) + np.uint64(seed)) * np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        x ^= x >> np.uint64(31)
    return (x % np.uint64(n)).astype(np.int64)


def _robust_sphere(v: np.ndarray, trials: int = 300, seed: int = _SEED,
                   quantile: float = 0.75) -> tuple[np.ndarray, float]:
    """Least-quantile sphere (circle) through random minimal sets: the robust start.

    Scored by the ``quantile`` of the radial residuals, so it is blind to up to a
    quarter of the readings being anything at all, yet cannot settle on a sphere through
    half of an uneven tumble (as the median would).
    """
    n, d = v.shape
    probe = v if n <= 500 else v[np.linspace(0, n - 1, 500).astype(int)]  # evenly through the capture
    best: tuple[float, np.ndarray, float] | None = None
    idx = _scattered_indices(seed, trials * (d + 1), n).reshape(trials, d + 1)
    a = np.concatenate([2 * v[idx], np.ones((trials, d + 1, 1))], axis=2)
    b = np.sum(v[idx] ** 2, axis=2)
    ok = np.abs(np.linalg.det(a)) > 1e-12 * np.max(np.abs(a), axis=(1, 2)) ** (d + 1)
    if np.any(ok):
        coef = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
        centers = coef[:, :d]
        r2 = coef[:, d] + np.sum(centers ** 2, axis=1)
        good = r2 > 0
        centers, radii = centers[good], np.sqrt(r2[good])
        ordered = np.sort(probe, axis=0)  # the 2nd and 98th percentiles (np.quantile loads numpy.ma: 50 ms)
        lo, hi = ordered[int(0.02 * (len(probe) - 1))], ordered[int(0.98 * (len(probe) - 1))]
        r_max = 2.0 * float(np.linalg.norm(hi - lo))  # a sphere far larger than the data is a plane in disguise
        plausible = radii < r_max
        centers, radii = centers[plausible], radii[plausible]
        if len(radii):
            # |p - c|^2 by one product, not a 3-D array; then | |p - c| - r | in place (trials x probe readings)
            res = 2.0 * centers @ probe.T
            np.subtract(np.sum(probe ** 2, axis=1)[None, :], res, out=res)
            res += np.sum(centers ** 2, axis=1)[:, None]
            np.maximum(res, 0.0, out=res)
            np.sqrt(res, out=res)
            res -= radii[:, None]
            np.abs(res, out=res)
            k = min(int(quantile * probe.shape[0]), probe.shape[0] - 1)
            res.partition(k, axis=1)
            scores = res[:, k]
            i = int(np.argmin(scores))
            best = (float(scores[i]), centers[i], float(radii[i]))
    if best is None:
        return _sphere_through(v)
    c, r = best[1], best[2]
    # a start: the sphere through a few thousand readings evenly through the capture is as good as through all
    near = v[np.linspace(0, n - 1, ROUNDS_SAMPLE).astype(int)] if n > ROUNDS_SAMPLE else v
    keep = np.abs(np.linalg.norm(near - c, axis=1) / r - 1.0) < 0.5
    if keep.sum() > d + 1:
        c, r = _sphere_through(near[keep])
    return c, r


_TRIU = {n: np.triu_indices(n) for n in (2, 3)}  # the upper triangle's indices (np.triu_indices costs 10 us a call)


def _sym_from_params(p: np.ndarray, n: int) -> np.ndarray:
    rows, cols = _TRIU[n]
    a = np.empty((n, n))
    a[rows, cols] = p
    a[cols, rows] = p
    return a


def _geometric_jacobian(unit: np.ndarray, d: np.ndarray, am: np.ndarray) -> np.ndarray:
    """d|A (m - c)| / d[c, upper(A)] for every reading, axis by axis: unit = A (m - c) / |A (m - c)| and d = m - c
    as (dims, n) arrays; returns (parameters, n).

    Row by row (d/dA_ij is E_ij + E_ji, one entry on the diagonal), each a contiguous run: products across rows
    of 2 or 3 cost several times as much on a large capture."""
    n = d.shape[0]
    jac = np.empty((n + n * (n + 1) // 2, d.shape[1]))
    np.matmul(-am.T, unit, out=jac[:n])  # d|w|/dc = -(w/|w|)^T A
    k = n
    for i in range(n):
        for j in range(i, n):
            row = jac[k]
            np.multiply(unit[i], d[j], out=row)
            if i != j:
                row += unit[j] * d[i]
            k += 1
    return jac


def refine_geometric(v: np.ndarray, center: np.ndarray, a: np.ndarray, iterations: int = 50,
                     weights: np.ndarray | None = None, gain_tol: float = 1e-12, vt: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on sqrt(w_i) (|A (m_i - c)| - 1) over symmetric A and c.

    Stops when a step gains less than ``gain_tol`` of the cost; ``iterations`` 0 takes one Gauss-Newton
    step (from a start at a sample's optimum). Returns (centre, A, covariance of
    [c, upper(A)] in units of the residual variance). ``vt``: ``v`` axis by axis, where the caller has it.
    """
    n = v.shape[1]
    vt = np.ascontiguousarray(v.T) if vt is None else vt  # axis by axis: each product runs over contiguous readings
    params = np.concatenate([center, a[_TRIU[n]]])
    sw = np.ones(len(v)) if weights is None else np.sqrt(np.asarray(weights, dtype=float))
    weighted = bool(np.any(sw != 1.0))
    lam = 1e-3

    def residuals(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The residuals and their Jacobian, (parameters, readings)."""
        am = _sym_from_params(p[n:], n)
        d = vt - p[:n, None]
        w = am @ d
        norm = _column_norms(w)
        w /= norm
        jac = _geometric_jacobian(w, d, am)
        r = norm - 1.0
        if weighted:
            return r * sw, jac * sw
        return r, jac

    if iterations == 0:  # one undamped Gauss-Newton step from a start already near the optimum, not re-checked
        # the normal equations summed over blocks of readings: a block's Jacobian stays in the cache, where the
        # whole one of 20,000 readings (1.4 MB) did not (a 20,000-row step took 4 times a 12,000-row one)
        jtj, jtr, cost = np.zeros((len(params), len(params))), np.zeros(len(params)), 0.0
        full_vt, full_sw = vt, sw
        for start in range(0, len(v), GN_BLOCK):
            vt, sw = full_vt[:, start:start + GN_BLOCK], full_sw[start:start + GN_BLOCK]
            r, jac = residuals(params)
            jtj += jac @ jac.T
            jtr += jac @ r
            cost += float(r @ r)
        sw = full_sw
        try:
            params = params + np.linalg.solve(jtj, -jtr)
            dof = max(float(np.sum(sw ** 2)) * (len(v) - len(params)) / max(len(v), 1), 1.0)
            cov = np.linalg.inv(jtj) * cost / dof
        except np.linalg.LinAlgError:
            cov = np.full((len(params), len(params)), np.nan)
        return params[:n], _sym_from_params(params[n:], n), cov
    r, jac = residuals(params)
    cost = float(r @ r)
    for _ in range(iterations):
        jtj = jac @ jac.T
        damped = jtj.copy()
        damped.flat[::len(jtj) + 1] += lam * (jtj.diagonal() + 1e-12)  # jtj + lam diag(diag(jtj) + 1e-12)
        try:
            step = np.linalg.solve(damped, -(jac @ r))
        except np.linalg.LinAlgError:
            break
        trial = params + step
        r_new, jac_new = residuals(trial)
        cost_new = float(r_new @ r_new)
        if np.isfinite(cost_new) and cost_new < cost:
            gain = cost - cost_new
            params, r, jac, cost = trial, r_new, jac_new, cost_new
            lam = max(lam / 10, 1e-12)
            if np.max(np.abs(step)) < 1e-10 * (1 + np.max(np.abs(params))) or gain <= gain_tol * cost:
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    dof = max(float(np.sum(sw ** 2)) * (len(r) - len(params)) / max(len(r), 1), 1.0)
    sigma2 = cost / dof
    try:
        cov = np.linalg.inv(jac @ jac.T) * sigma2
    except np.linalg.LinAlgError:
        cov = np.full((len(params), len(params)), np.nan)
    return params[:n], _sym_from_params(params[n:], n), cov


GN_BLOCK = 4096  # readings per block of the one-step Gauss-Newton's normal equations


def _column_dots(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a . b of each column of two (dims, n) arrays, as :func:`_column_norms`."""
    out = a[0] * b[0]
    for k in range(1, len(a)):
        out += a[k] * b[k]
    return out


def _column_norms(w: np.ndarray) -> np.ndarray:
    """|w| of each column of ``w`` (dims, n): sums of contiguous runs, not a reduction across rows of 2 or 3."""
    out = w[0] * w[0]
    for k in range(1, len(w)):
        out += w[k] * w[k]
    return np.sqrt(out, out=out)


def _residual_rms(corrected: np.ndarray, strength: float, w: np.ndarray | None = None) -> float:
    r2 = (np.linalg.norm(corrected, axis=1) / strength - 1.0) ** 2
    return float(np.sqrt(np.average(r2, weights=w)))


def _robust_sigma(r: np.ndarray, limits: FitLimits) -> float:
    return max(1.4826 * float(_median(np.abs(r))), limits.min_sigma_relative)


class _QuadricFit(NamedTuple):
    """A robust fit's state (internal: a NamedTuple costs a fresh process a tenth of a dataclass's 0.3 ms)."""

    center: np.ndarray
    a: np.ndarray
    cov: np.ndarray
    inliers: np.ndarray  # bool over every reading
    outliers: np.ndarray  # bool over every reading: usable but off the fit
    radial: np.ndarray | None = None  # |A (m - c)| - 1 of every reading under this fit (inf where not usable)
    judged: _Radial | None = None  # the pass over the usable readings that gave ``radial``

    def residual_rms(self, v: np.ndarray, w: np.ndarray) -> float:
        """RMS of (|corrected| - strength) / strength over the inliers: |A (m - c)| - 1, as the rounds left it."""
        r = self.radial[self.inliers] if self.radial is not None else (
            np.linalg.norm((v[self.inliers] - self.center) @ self.a.T, axis=1) - 1.0)
        return float(np.sqrt(np.average(r ** 2, weights=w[self.inliers])))

    def directions(self, v: np.ndarray) -> np.ndarray:
        """The inliers' unit directions A (m - c) / |A (m - c)|, from the last pass where the fit kept it."""
        if self.judged is None:
            return _unit((_rows(v, self.inliers) - self.center) @ self.a.T)
        keep = self.inliers[self.judged.usable]
        aw, norm = (self.judged.aw, self.judged.norm) if keep.all() else (np.compress(keep, self.judged.aw, axis=1),
                                                                          self.judged.norm[keep])
        return (aw / np.where(norm > 0, norm, 1.0)).T  # (n, dims), each axis one contiguous run


class _Radial(NamedTuple):
    """One pass over the usable readings under a fit: A (m - c), its length, and |A (m - c)| - 1 of every reading."""

    usable: np.ndarray  # bool over every reading
    aw: np.ndarray  # A (m - c) of the usable readings, axis by axis: (dims, n usable)
    norm: np.ndarray  # |A (m - c)| of the usable readings
    r: np.ndarray  # |A (m - c)| - 1 of every reading, inf where not usable


def _radial(vt: np.ndarray, usable: np.ndarray, center: np.ndarray, a: np.ndarray) -> _Radial:
    """|A (m - c)| - 1 of the usable readings ``vt`` (axis by axis, (dims, n)).

    Computed as A m - A c over contiguous runs, in place where it can be: on a large capture each fresh
    array costs more than the arithmetic (the pages are new to the process), and rows of 2 or 3 cost
    many times whole runs."""
    # np.compress, not vt[:, usable]: a mask on the second axis gives rows strided by the axes (four times slower)
    aw = a @ (vt if usable.all() else np.compress(usable, vt, axis=1))
    aw -= (a @ center)[:, None]
    norm = _column_norms(aw)
    if usable.all():
        return _Radial(usable, aw, norm, norm - 1.0)
    r = np.full(vt.shape[1], np.inf)
    r[usable] = norm - 1.0
    return _Radial(usable, aw, norm, r)


ROUNDS_SAMPLE = 2000  # the trimming rounds of a larger capture run on this many readings
FINAL_ROWS = 20_000  # then one Gauss-Newton step on at most this many kept readings, and every reading judged


def _trim_rounds(v: np.ndarray, w: np.ndarray, usable: np.ndarray, inl: np.ndarray, center: np.ndarray,
                 a: np.ndarray, limits: FitLimits, refine: bool, rounds: int = 8, gain_tol: float = 1e-12,
                 iterations: int = 50, max_rows: int | None = None, vt: np.ndarray | None = None) -> _QuadricFit:
    """Fit the kept readings, keep those within ``outlier_sigmas`` robust sigmas, repeat until the set is stable.

    With ``max_rows`` the refinement runs on at most that many kept readings, evenly through the capture
    (every usable reading is still judged against the fit). Returns the fit, with the kept readings and every
    usable reading's |A (m - c)| - 1 under it. ``vt``: the readings axis by axis, when the caller has them."""
    vt = np.ascontiguousarray(v.T) if vt is None else vt
    cov = np.full((len(center) + len(a) * (len(a) + 1) // 2,) * 2, np.nan)
    judged = _Radial(usable, np.empty((v.shape[1], 0)), np.empty(0), np.full(len(v), np.inf))
    stale = False  # an algebraic refit after the last residuals: they are not this fit's
    for _ in range(rounds):
        if refine:
            rows = np.flatnonzero(inl)
            if max_rows is not None and len(rows) > max_rows:
                rows = rows[np.linspace(0, len(rows) - 1, max_rows).astype(int)]
            center, a, cov = refine_geometric(v[rows], center, a, iterations, weights=w[rows], gain_tol=gain_tol)
        judged = _radial(vt, usable, center, a)
        stale = False
        spread_rows = inl if max_rows is None or not refine else rows  # the MAD of the rows the fit used
        sigma = _robust_sigma(judged.r[spread_rows], limits)
        new = usable & (np.abs(judged.r) <= limits.outlier_sigmas * sigma)
        if np.array_equal(new, inl) or new.sum() <= v.shape[1] * 3:
            break
        inl = new
        if not refine:
            center, q = _algebraic_quadric(v[inl], w[inl])
            a = _sqrtm_spd(q)
            stale = True
    if stale:
        judged = _radial(vt, usable, center, a)
    return _QuadricFit(center, a, cov, inl, usable & ~inl, judged.r, judged)


def _final_step(s: _Screened, vt: np.ndarray, usable: np.ndarray, candidates: np.ndarray, rounds: _QuadricFit,
                limits: FitLimits) -> _QuadricFit:
    """A capture of more than FINAL_ROWS readings, from the sample's optimum (``rounds``): one Gauss-Newton step on
    the inliers among FINAL_ROWS readings evenly through it (judged by the sample's spread under its own fit, as
    the whole capture's at the sample's rows would be: one pass over every reading fewer), then every usable
    reading judged once under that fit."""
    v, w = s.v, s.w
    rows = candidates[np.linspace(0, len(candidates) - 1, FINAL_ROWS).astype(int)]
    near = _radial(np.take(vt, rows, axis=1), np.ones(len(rows), dtype=bool), rounds.center, rounds.a).r
    assert rounds.radial is not None
    rows = rows[np.abs(near) <= limits.outlier_sigmas * _robust_sigma(rounds.radial, limits)]
    center, a, cov = refine_geometric(v[rows], rounds.center, rounds.a, 0, weights=w[rows],
                                      vt=np.take(vt, rows, axis=1))
    judged = _radial(vt, usable, center, a)
    inl = usable & (np.abs(judged.r) <= limits.outlier_sigmas * _robust_sigma(judged.r[rows], limits))
    return _QuadricFit(center, a, cov, inl, usable & ~inl, judged.r, judged)


def _robust_quadric(s: _Screened, limits: FitLimits, refine: bool = True,
                    start: tuple[np.ndarray, float] | None = None) -> _QuadricFit:
    """Trimmed geometric fit from a robust start.

    Least-quantile sphere -> readings within 50 % of it -> weighted algebraic quadric ->
    Levenberg-Marquardt; then every usable reading more than ``outlier_sigmas`` robust
    sigmas off the ellipsoid is set aside and the fit repeated until the set stops changing
    (on a sample of ``ROUNDS_SAMPLE`` readings for a large capture, then on all of them).
    The final fit uses only the kept readings: an excluded reading does not move it.
    """
    usable = s.usable
    v, w = s.v, s.w
    c0, r0 = start if start is not None else _robust_sphere(v[usable])
    if usable.sum() > ROUNDS_SAMPLE:
        # the rounds on the sample's own rows (in the capture's order): no pass over the whole capture per round
        candidates = np.flatnonzero(usable)
        sample = candidates[np.linspace(0, len(candidates) - 1, ROUNDS_SAMPLE).astype(int)]
        vs, ws = v[sample], w[sample]
        near = np.abs(np.linalg.norm(vs - c0, axis=1) / r0 - 1.0) < 0.5
        if near.sum() <= v.shape[1] * 3:
            near = np.ones(len(vs), dtype=bool)
        center, q = _algebraic_quadric(vs[near], ws[near])
        a = _sqrtm_spd(q)
        rounds = _trim_rounds(vs, ws, np.ones(len(vs), dtype=bool), near, center, a, limits, refine)
        vt = s.columns()
        if refine and len(candidates) > FINAL_ROWS:
            return _final_step(s, vt, usable, candidates, rounds, limits)
        r = _radial(vt, usable, rounds.center, rounds.a).r
        inl = usable & (np.abs(r) <= limits.outlier_sigmas * _robust_sigma(r[sample], limits))
        # from the sample's optimum more readings move the fit little: one Gauss-Newton step on up to FINAL_ROWS
        # (beyond, the hard iron's scatter is far below any figure judged), then every reading judged once
        return _trim_rounds(v, w, usable, inl, rounds.center, rounds.a, limits, refine, rounds=1, iterations=0,
                            max_rows=FINAL_ROWS, vt=vt)
    d0 = v - c0
    inl = usable & (np.abs(np.sqrt(np.einsum("ij,ij->i", d0, d0)) / r0 - 1.0) < 0.5)
    if inl.sum() <= v.shape[1] * 3:
        inl = usable.copy()
    center, q = _algebraic_quadric(v[inl], w[inl])
    a = _sqrtm_spd(q)
    return _trim_rounds(v, w, usable, inl, center, a, limits, refine, vt=s.columns())


def _mark_outliers(s: _Screened, outliers: np.ndarray) -> None:
    s.mark(np.flatnonzero(outliers), Exclusion.OUTLIER.value)
    s.judge.excluded = s.excluded()


def _outlier_gate(s: _Screened, fit_outliers: np.ndarray, n_usable: int, limits: FitLimits) -> None:
    s.judge.at_most("outlier fraction", float(fit_outliers.sum()) / max(n_usable, 1), limits.max_outlier_fraction,
                    Cause.OUTLIERS, "many readings lie off any one ellipse: interference that comes and goes, a "
                    "loose sensor, or glitches on the link")


def _magnitude_outlier_limit(corrected: np.ndarray, strength: float, limits: FitLimits) -> float:
    """The |(|corrected| / strength) - 1| beyond which a reading is an outlier under this fit (for apply)."""
    r = np.linalg.norm(corrected, axis=1) / strength - 1.0
    return float(limits.outlier_sigmas * _robust_sigma(r - _median(r), limits))


def _result(model: Model, s: _Screened, center: np.ndarray, a_unit: np.ndarray, cov: np.ndarray | None,
            coverage: float, limits: FitLimits, rotation: np.ndarray | None = None, heading_offset: float = 0.0,
            notes: tuple[str, ...] = (), extra: dict | None = None, radial: np.ndarray | None = None) -> FitResult:
    """The result of a fit with unit-sphere matrix ``a_unit``; ``radial``: every reading's |A (m - c)| - 1 under it,
    when the fit has them (else computed here)."""
    m_unit, strength = _unit_det(a_unit)
    keep = s.usable
    rot = np.eye(len(center)) if rotation is None else rotation
    if radial is None:
        aw = (s.v[keep] - center) @ a_unit.T
        r = np.sqrt(np.einsum("ij,ij->i", aw, aw)) - 1.0
    else:
        r = radial[keep]
    sigma = tuple(float(math.sqrt(max(cov[i, i], 0.0))) if cov is not None and np.isfinite(cov[i, i])
                  else float("nan") for i in range(len(center)))
    excluded = s.excluded()
    spread = r if len(r) <= FINAL_ROWS else r[np.linspace(0, len(r) - 1, FINAL_ROWS).astype(int)]  # a MAD
    extra = {**(extra or {}), "outlier_limit": float(limits.outlier_sigmas * _robust_sigma(spread - _median(spread),
                                                                                            limits)),
             **_moved(limits)}
    return FitResult(model, tuple(float(x) for x in center), tuple(tuple(float(x) for x in row) for row in m_unit),
                     tuple(tuple(float(x) for x in row) for row in rot), float(heading_offset), float(strength),
                     float(np.sqrt(np.average(r ** 2, weights=s.w[keep]))), float(coverage), int(keep.sum()),
                     len(excluded), sigma, tuple(s.judge.gates), notes, extra, excluded)


AXES = "xyz"


@dataclass(frozen=True)
class Rail:
    """Rows of one axis at one identical extreme value: the sensor or its ADC at the end of its range."""

    axis: int
    side: str  # "upper" or "lower"
    value: float
    rows: int

    def describe(self, n: int) -> str:
        return f"{AXES[self.axis]} at its {self.side} rail {self.value:.6g} in {self.rows} rows ({self.rows / n:.1%})"


def find_rails(v: np.ndarray, limits: FitLimits = DEFAULT_LIMITS,
               columns: np.ndarray | None = None) -> tuple[list[Rail], np.ndarray]:
    """Rails: an axis's extreme value shared exactly by at least ``min_rail_fraction`` of the rows (and 5), and by
    more than twice as many rows as any value between the extremes, or more than the band of 2 % of the range
    next to it holds (a pile at one value, not the dwell of a slow turn at its extreme, nor integer codes);
    returns them and the rows at any of them. ``columns``: ``v`` axis by axis, where the caller has it."""
    n = len(v)
    at_any = np.zeros(n, dtype=bool)
    rails: list[Rail] = []
    if n == 0:
        return rails, at_any
    need = max(5, math.ceil(limits.min_rail_fraction * n))
    for k, col in enumerate(np.ascontiguousarray(v.T) if columns is None else columns):  # each axis one run
        if max(int(np.count_nonzero(col == col.max())), int(np.count_nonzero(col == col.min()))) < need:
            continue
        values, counts = np.unique(col, return_counts=True)
        if len(values) < 3:
            continue
        inner = int(counts[1:-1].max())
        span = float(values[-1] - values[0])
        for side, i in (("upper", -1), ("lower", 0)):
            count = int(counts[i])
            at = col == values[i]
            band = int((np.abs(col - values[i]) <= 0.02 * span).sum()) - count
            if count < need or (count <= 2 * inner and count <= band):
                continue
            if len(np.unique(v[at], axis=0)) * 2 < count:
                continue  # one reading repeated is a still board, not a rail
            rails.append(Rail(k, side, float(values[i]), count))
            at_any |= at
    return rails, at_any


RANGE_MARGIN = 0.005  # within this share of a declared range of its end, a reading is at the rail


def declared_rails(v: np.ndarray, field_range: tuple[float, float]) -> tuple[list[Rail], np.ndarray]:
    """Rows at or within RANGE_MARGIN of either end of a declared range (the ADC's full scale), per axis."""
    lo, hi = field_range
    margin = RANGE_MARGIN * (hi - lo)
    at_any = np.zeros(len(v), dtype=bool)
    rails = []
    for k, col in enumerate(np.ascontiguousarray(v.T)):
        for side, at, value in (("upper", col >= hi - margin, hi), ("lower", col <= lo + margin, lo)):
            count = int(np.count_nonzero(at))
            if count:
                rails.append(Rail(k, side, float(value), count))
                at_any |= at
    return rails, at_any


def _saturation(s: _Screened, limits: FitLimits) -> list[Rail]:
    """Rows at a rail out (reason ``saturated``), and the share of them judged."""
    usable = s.usable
    rails, at = find_rails(s.v, limits, s.columns()) if usable.all() else find_rails(s.v[usable], limits)
    if s.field_range is not None:
        near, at_range = declared_rails(_rows(s.v, usable), s.field_range)
        rails, at = rails + near, at | at_range
    if not rails:
        return rails
    idx = np.flatnonzero(usable)[at]
    s.mark(idx, Exclusion.SATURATED.value)
    s.judge.excluded = s.excluded()
    n = int(usable.sum())
    s.judge.at_most("saturated fraction", len(idx) / n, limits.max_saturated_fraction, Cause.SATURATED,
                    _rail_hint(rails, len(s.v)))
    return rails


def _rail_hint(rails: list[Rail], n: int) -> str:
    return ("; ".join(r.describe(n) for r in rails) + ": the sensor saturated (a magnet near, or a range too small "
            "for the field); those rows are excluded")


def _dead_axis_gate(judge: _Judge, v: np.ndarray, limits: FitLimits) -> None:
    """An axis that reads the same (within its noise) in every row while the others show the board turned
    through more than a plane: a dead or stuck sensor axis, not a motion the user can mend."""
    dims = v.shape[1]
    spread = np.std(v, axis=0)
    for k in range(dims):
        others = [j for j in range(dims) if j != k]
        ref = float(_median(spread[others]))
        if not ref > 0 or spread[k] > limits.max_dead_axis_spread * ref:
            continue
        if dims == 3 and spread[k] > 0 and _lies_on_a_conic(v[:, others]):
            continue  # a level turn: the vertical field is constant, the other two go round an ellipse
        if dims == 2 and spread[k] > 0:
            continue  # a turn about the wrong axis: the turn-flatness gate names it
        judge.refuse(f"{AXES[k]} axis spread", float(spread[k] / ref), limits.max_dead_axis_spread, ">",
                     Cause.DEAD_AXIS,
                     f"the {AXES[k]} axis reads {float(_median(v[:, k])):.6g} (within its noise) in every row while "
                     f"the others vary: a dead or stuck {AXES[k]} sensor (a broken bridge, an open or shorted channel, "
                     f"a set/reset that no longer flips); check the sensor and its wiring, not the motion")


def _lies_on_a_conic(v2: np.ndarray) -> bool:
    """The two axes trace an ellipse (a level turn) rather than fill a disc (a tumble with the third axis dead)."""
    try:
        center, q = _algebraic_quadric(v2)
        a = _sqrtm_spd(q)
    except (_NotAQuadric, np.linalg.LinAlgError):
        return False
    r = np.linalg.norm((v2 - center) @ a.T, axis=1) - 1.0
    return float(np.sqrt(np.mean(r ** 2))) < 0.1


@dataclass(frozen=True)
class Drift:
    """A linear walk of the offset over the capture: ``offset(tau) = offset_mid + walk * tau``, tau -0.5 .. 0.5."""

    walk: tuple[float, ...]  # the offset's change from the capture's start to its end, in the field's unit
    fraction: float  # |walk| / field strength
    span: float  # the capture's length: seconds with a time column, else rows
    timed: bool

    def rate_text(self, unit: str = "") -> str:
        size = float(np.linalg.norm(self.walk))
        u = f" {unit}" if unit else ""
        if self.timed and self.span > 0:
            return f"{size / self.span * 60:.4g}{u} per minute"
        return f"{size / max(self.span, 1) * 1000:.4g}{u} per 1,000 rows"

    def as_dict(self) -> dict:
        size = float(np.linalg.norm(self.walk))
        per = (size / self.span * 60 if self.timed and self.span > 0 else size / max(self.span, 1) * 1000)
        return {"walk": list(self.walk), "fraction_of_field": self.fraction, "rate": per,
                "rate_per": "minute" if self.timed else "1000 rows", "span": self.span,
                "span_unit": "s" if self.timed else "rows"}


def _tau(time_s: ArrayLike | None, n: int) -> tuple[np.ndarray, float, bool]:
    """Each row's place in the capture (-0.5 at its start, 0.5 at its end), the capture's span, and whether timed."""
    if time_s is not None:
        t = np.asarray(time_s, dtype=float)
        if t.shape != (n,):
            raise ValueError(f"times must be one per reading ({n}), not shape {t.shape}")
        lo, hi = float(np.min(t)), float(np.max(t))
        if hi > lo and np.all(np.isfinite(t)):
            return (t - lo) / (hi - lo) - 0.5, hi - lo, True
    span = max(n - 1, 1)
    return np.arange(n) / span - 0.5, float(span), False


def estimate_drift(v: np.ndarray, tau: np.ndarray, center: np.ndarray, a: np.ndarray, iterations: int = 4,
                   weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton on |A (m - c - d tau)| - 1 over c, symmetric A and the walk d, from d = 0 (the kept rows).

    Shape and centre move with the walk, so a model error that looks like a walk in one part of the
    tumble is not all blamed on it. Returns (c, A, d).
    """
    n = v.shape[1]
    d = np.zeros(n)
    vt = np.ascontiguousarray(v.T)  # axis by axis, as refine_geometric
    sw = np.ones(len(v)) if weights is None else np.sqrt(weights)
    for _ in range(iterations):
        x = vt - (center[:, None] + np.outer(d, tau))
        w = a @ x
        norm = _column_norms(w)
        shape = _geometric_jacobian(w / norm, x, a)
        jw = np.concatenate([shape, shape[:n] * tau]) * sw
        jtj = jw @ jw.T
        rhs = jw @ (-(norm - 1.0) * sw)
        try:  # the normal equations, scaled to unit diagonal (as lstsq, a fraction of its time)
            scale = 1.0 / np.sqrt(np.maximum(np.diag(jtj), 1e-300))
            step = scale * np.linalg.solve(jtj * np.outer(scale, scale), scale * rhs)
        except np.linalg.LinAlgError:
            step, *_ = np.linalg.lstsq(jw.T, -(norm - 1.0) * sw, rcond=None)
        center = center + step[:n]
        a = a + _sym_from_params(step[n:-n], n)
        d = d + step[-n:]
        if np.max(np.abs(step)) < 1e-12 * (1 + np.max(np.abs(center))):
            break
    return center, a, d


def _drift_step(s: _Screened, fit: _QuadricFit, limits: FitLimits, time_s: ArrayLike | None,
                unit: str | None) -> tuple[_QuadricFit, dict, tuple[str, ...]]:
    """The offset's walk over the capture, estimated with the shape (:func:`estimate_drift`).

    Within ``max_drift_fraction`` of the field the fit stays as it is (the offset is the capture's
    mean). Beyond it: refused as ``drift`` unless ``fit_drift`` (the default), when the readings are
    taken to the capture's middle and the fit is the drift model's, said in a note. Returns the fit,
    the result's extra (``drift``) and notes.
    """
    tau, span, timed = _tau(time_s, len(s.v))
    inl = fit.inliers
    rows = np.flatnonzero(inl)
    if len(rows) > ROUNDS_SAMPLE:  # the walk is judged on readings evenly through the capture
        rows = rows[np.linspace(0, len(rows) - 1, ROUNDS_SAMPLE).astype(int)]
    c, a, d = estimate_drift(s.v[rows], tau[rows], fit.center, fit.a, weights=s.w[rows])
    _, strength = _unit_det(a)
    drift = Drift(tuple(float(x) for x in d), float(np.linalg.norm(d)) / strength, span, timed)
    info = drift.as_dict()
    if drift.fraction <= limits.max_drift_fraction:
        info["fitted"], info["offset_at"] = False, "the capture's mean (a walk this small is not fitted)"
        return fit, {"drift": info}, ()
    if not limits.fit_drift:
        s.judge.at_most("drift fraction", drift.fraction, limits.max_drift_fraction, Cause.DRIFT,
                        f"the offset walks {drift.rate_text(unit or '')} ({drift.fraction:.1%} of the field over the "
                        f"capture): a sensor warming up, a cable or magnet that moved; let it settle and capture "
                        f"again, or fit a linear drift (fit_drift)")
    if len(rows) < inl.sum():  # fitted: on every kept reading
        c, a, d = estimate_drift(s.v[inl], tau[inl], fit.center, fit.a, weights=s.w[inl])
        drift = Drift(tuple(float(x) for x in d), float(np.linalg.norm(d)) / _unit_det(a)[1], span, timed)
        info = drift.as_dict()
    s.v = s.v - np.outer(tau, d)  # every reading as it would have read at the capture's middle
    info["fitted"], info["offset_at"] = True, "the capture's middle"
    note = (f"linear drift fitted: the offset walked {', '.join(f'{x:+.4g}' for x in d)} over the capture "
            f"({drift.rate_text(unit or '')}, {drift.fraction:.2%} of the field); the offset is the capture's "
            f"middle, the end's is that plus half the walk")
    return _QuadricFit(c, a, fit.cov, fit.inliers, fit.outliers), {"drift": info}, (note,)


def _quadric_model(s: _Screened, limits: FitLimits, refine: bool = True) -> tuple[_QuadricFit, float]:
    """The robust fit and the judged coverage; a failure to find an ellipsoid is blamed on what caused it."""
    dims = s.v.shape[1]
    judge = s.judge
    rails = _saturation(s, limits)
    usable = s.usable
    vu = _rows(s.v, usable)
    c0, r0 = _robust_sphere(vu)
    n_usable = len(vu)
    min_points = limits.min_points_2d if dims == 2 else limits.min_points_3d
    _points_gate(judge, n_usable, min_points, dims, _unit(vu - c0) if n_usable < min_points else None, limits)
    # the statistics of the whole capture from readings evenly through it (a large capture: a few thousand)
    few = vu[np.linspace(0, n_usable - 1, ROUNDS_SAMPLE).astype(int)] if n_usable > ROUNDS_SAMPLE else vu
    _dead_axis_gate(judge, few, limits)
    judge.at_most("still fraction", _still_fraction(few), limits.max_still_fraction, Cause.STILL_BOARD,
                  "one attitude fills much of the capture: the board lay still; turn it throughout the capture")
    if dims == 2:
        x = s.v[usable] - np.average(s.v[usable], axis=0)
        ev = np.linalg.eigvalsh(x.T @ x / len(x))
        judge.at_least("turn flatness", math.sqrt(max(ev[0], 0.0) / ev[1]) if ev[1] > 0 else 0.0,
                       limits.min_turn_flatness_2d, Cause.TURN_NOT_IN_PLANE,
                       "one axis hardly changes: the turn is not in the plane of these two axes (the wrong axis "
                       "pair, or the board turned about the wrong axis)")
    else:
        judge.at_least("direction spread", direction_spread(few, c0), limits.min_direction_spread_3d,
                       Cause.PARTIAL_COVERAGE, "the readings lie near a plane: tilt the board, not only turn it")
    try:
        fit = _robust_quadric(s, limits, refine, (c0, r0))
    except (_NotAQuadric, np.linalg.LinAlgError):
        _coverage_gates(judge, _unit(s.v[usable] - c0), limits)
        judge.refuse("ellipsoid definiteness" if dims == 3 else "ellipse definiteness", 0.0, 0.0, ">",
                     Cause.NOT_ONE_ROTATION, "the readings do not lie on one ellipse/ellipsoid: interference that "
                     "changed during the capture, or readings of more than one board")
        raise AssertionError("unreachable") from None
    _mark_outliers(s, fit.outliers)
    u = fit.directions(s.v)
    try:
        coverage = _coverage_gates(judge, u, limits)
    except FitRefused as exc:
        if not rails:
            raise
        judge.refuse(f"{exc.gate.name} without the saturated rows", exc.gate.value, exc.gate.threshold,
                     exc.gate.rule, Cause.SATURATED,
                     _rail_hint(rails, len(s.v)) + ", and what is left does not "
                     "cover every direction: capture again away from magnets, or at a larger range")
    _outlier_gate(s, fit.outliers, n_usable, limits)
    judge.at_least("points kept", int(fit.inliers.sum()), limits.min_points_2d if dims == 2 else limits.min_points_3d,
                   Cause.TOO_FEW_POINTS, "too few readings are left once the outliers are out")
    return fit, coverage


# --- models ------------------------------------------------------------------------------------------

def fit_bidirectional(first: ArrayLike, second: ArrayLike) -> FitResult:
    """Eq. 12, 13: hard iron from two readings 180 degrees apart, H_i = (H_1 + H_2) / 2."""
    h1, h2 = np.asarray(first, dtype=float), np.asarray(second, dtype=float)
    if h1.shape != h2.shape or h1.ndim != 1 or len(h1) not in (2, 3):
        raise ValueError("bidirectional calibration takes two readings of 2 or 3 components")
    center = (h1 + h2) / 2.0
    strength = float(np.linalg.norm(h1 - h2) / 2.0)
    if not strength > 0:
        raise FitRefused(Gate("field strength", 0.0, 0.0, False, ">"), "the two readings are the same")
    n = len(h1)
    v = np.vstack([h1, h2])
    return FitResult(Model.BIDIRECTIONAL, tuple(float(x) for x in center),
                     tuple(tuple(float(x) for x in row) for row in np.eye(n)),
                     tuple(tuple(float(x) for x in row) for row in np.eye(n)), 0.0, strength,
                     _residual_rms(v - center, strength), 0.0, 2, 0, (float("nan"),) * n, (),
                     ("hard iron only (note section 7): soft iron, sensitivity difference and non-orthogonality "
                      "stay uncorrected",))


def _kind(kind: FieldKind | str | None, dims: int) -> FieldKind:
    if kind is None:
        return FieldKind.HORIZONTAL if dims == 2 else FieldKind.TOTAL
    return FieldKind(kind)


def fit_ellipse(m: ArrayLike, *, flags: ArrayLike | None = None, weights: ArrayLike | None = None,
                expected_strength: float | None = None, expected_kind: FieldKind | str | None = None,
                limits: FitLimits = DEFAULT_LIMITS, unit: str | None = None,
                time_s: ArrayLike | None = None, field_range: tuple[float, float] | None = None) -> FitResult:
    """2-D ellipse from a free rotation: hard iron, soft iron, ΔS and β in one symmetric correction.

    Robust: all-zero and flagged readings are out first, outliers are found against a
    least-median start and set aside (``FitResult.excluded``). ``weights`` weight each
    reading's squared residual. An ellipse cannot see a constant rotation:
    heading_offset_deg stays 0 until :func:`align_heading` sets it from a reference. A
    level turn measures the horizontal field, so ``expected_kind`` must be horizontal.
    """
    kind = _kind(expected_kind, 2)
    if expected_strength is not None and kind is not FieldKind.HORIZONTAL:
        raise ValueError("a level turn (x, y) measures the horizontal field only: expect the horizontal field")
    s = _screen(m, 2, flags, weights, limits, limits.min_points_2d)
    s.field_range = field_range
    fit, coverage = _quadric_model(s, limits)
    fit, extra, drift_notes = _drift_step(s, fit, limits, time_s, unit)
    judge = s.judge
    m_unit, strength = _unit_det(fit.a)
    judge.at_most("residual", fit.residual_rms(s.v, s.w),
                  limits.max_residual_rms, Cause.RESIDUAL,
                  "the kept readings do not lie on one ellipse: interference that changed during the turn")
    _axis_ratio_gate(judge, fit.a, limits)
    _check_strength(judge, strength, expected_strength, kind, limits, unit)
    return _result(Model.ELLIPSE, s, fit.center, fit.a, fit.cov, coverage, limits, radial=fit.radial,
                   notes=drift_notes + ("a constant heading rotation is invisible to an ellipse: it is taken from a "
                                        "reference heading (align_heading) or left at 0",), extra=extra)


def align_heading(result: FitResult, m: ArrayLike, reference_heading_deg: ArrayLike,
                  limits: FitLimits = DEFAULT_LIMITS) -> FitResult:
    """The constant rotation from readings at known headings (at least 10, averaged on the circle)."""
    v = np.atleast_2d(np.asarray(m, dtype=float))
    ref = np.atleast_1d(np.asarray(reference_heading_deg, dtype=float))
    if len(ref) == 1 and len(v) > 1:
        ref = np.full(len(v), ref[0])
    judge = _Judge()
    gate = judge.at_least("reference readings", len(v), limits.min_reference_points,
                          Cause.TOO_FEW_REFERENCE_READINGS, "average at least 10 readings at the reference heading")
    c = result.apply(v)
    measured = heading_deg(c[:, 0], c[:, 1])
    delta = np.radians(ref - measured)
    offset = math.degrees(math.atan2(np.mean(np.sin(delta)), np.mean(np.cos(delta))))
    notes = result.notes + (f"heading rotation {offset:+.3f} deg from {len(v)} reference readings",)
    return replace(result, heading_offset_deg=offset, gates=result.gates + (gate,), notes=notes,
                   extra=dict(result.extra))


def _lmeds_reference(design: np.ndarray, v: np.ndarray, trials: int = 150, seed: int = _SEED) -> np.ndarray:
    """Least-median start of m = design @ coef over random triples of readings (robust to half outliers)."""
    n = len(v)
    rng = np.random.default_rng(seed)
    best: tuple[float, np.ndarray] | None = None
    for _ in range(trials):
        idx = rng.choice(n, 3, replace=False)
        try:
            coef = np.linalg.solve(design[idx], v[idx])
        except np.linalg.LinAlgError:
            continue
        det = abs(float(np.linalg.det(coef[1:, :2].T)))
        if not det > 0:
            continue
        score = float(_median(np.linalg.norm(v - design @ coef, axis=1))) / math.sqrt(det)
        if best is None or score < best[0]:
            best = (score, coef)
    if best is None:
        return np.linalg.lstsq(design, v, rcond=None)[0]
    return best[1]


def _weighted_lstsq(design: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    sw = np.sqrt(w)[:, None]
    return np.linalg.lstsq(design * sw, v * sw, rcond=None)[0]


def _robust_reference(design: np.ndarray, v3: np.ndarray, s: _Screened, limits: FitLimits
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Least-median start, then least squares on the readings within ``outlier_sigmas`` of it, until stable."""
    usable = s.usable
    coef = _lmeds_reference(design[usable], v3[usable])
    err = np.full(len(v3), np.inf)

    def errors(c: np.ndarray) -> None:
        strength = math.sqrt(abs(float(np.linalg.det(c[1:, :2].T)))) or 1.0
        err[usable] = np.linalg.norm(v3[usable] - design[usable] @ c, axis=1) / strength

    errors(coef)
    inl = usable & (err < 0.5)
    if inl.sum() < 3:
        inl = usable.copy()
    for _ in range(8):
        coef = _weighted_lstsq(design[inl], v3[inl], s.w[inl])
        errors(coef)
        sigma = max(float(_median(err[inl])) / 1.1774, limits.min_sigma_relative)  # Rayleigh median
        new = usable & (err <= limits.outlier_sigmas * sigma)
        if np.array_equal(new, inl) or new.sum() < 3:
            break
        inl = new
    return coef, inl


def _turn_plane_gates(judge: _Judge, coef: np.ndarray, limits: FitLimits, kept: np.ndarray,
                      w: np.ndarray) -> None:
    """The turn is about the board's z axis: the x-y turn carries the field's whole variation, and both x and y turn.

    With z recorded, the in-plane fraction is the variance the x-y turn explains over the
    variance of all three axes: a level turn is 1, a roll or a tumble with a heading column far
    less (z changes, and not with the known angle only).
    """
    d = coef[1:, :2].T
    if coef.shape[1] == 3:
        explained = float(np.sum(d ** 2)) / 2.0  # a turn's (a cos + b sin) has variance (a^2 + b^2) / 2
        total = float(np.sum(np.average((kept - np.average(kept, axis=0, weights=w)) ** 2, axis=0, weights=w)))
        judge.at_least("in-plane fraction", explained / total if total > 0 else 0.0,
                       limits.min_in_plane_fraction, Cause.TURN_NOT_IN_PLANE,
                       "much of the turning field is in z: the turn is not about the board's z axis (level the "
                       "board, or the axes are mislabelled)")
    sv = np.linalg.svd(d, compute_uv=False)
    judge.at_least("turn flatness", float(sv.min() / sv.max()) if sv.max() > 0 else 0.0, 1.0 / limits.max_axis_ratio,
                   Cause.TURN_NOT_IN_PLANE, "one axis hardly follows the known angle: the turn is not in the plane "
                   "of x and y (the wrong axis pair, or the board turned about the wrong axis)")


def fit_reference_angle(m: ArrayLike, heading_deg_known: ArrayLike, *, flags: ArrayLike | None = None,
                        weights: ArrayLike | None = None, expected_strength: float | None = None,
                        expected_kind: FieldKind | str | None = None,
                        limits: FitLimits = DEFAULT_LIMITS, unit: str | None = None) -> FitResult:
    """Least squares of m = c + D (cos ψ, -sin ψ) at known headings: the full 2-D model, rotation included.

    The correction is D^-1 scaled to the field strength sqrt(|det D|); D need not be
    symmetric, so β, ΔS, soft iron and the mounting rotation all come out of one fit.
    ``m`` is (n, 2), or (n, 3) when z was recorded: the fit uses x and y, and z says how much
    of the turning field stays out of the x-y plane (a turn about the wrong axis). Outliers
    are found against a least-median start and set aside. Gates: the magnitude residual and
    the heading residual against the known angles, besides points, coverage and the rest.
    """
    kind = _kind(expected_kind, 2)
    if expected_strength is not None and kind is not FieldKind.HORIZONTAL:
        raise ValueError("a turn at known headings measures the horizontal field only: expect the horizontal field")
    raw = np.asarray(m, dtype=float)
    if raw.ndim != 2 or raw.shape[1] not in (2, 3):
        raise ValueError(f"readings must be an (n, 2) or (n, 3) array, not {raw.shape}")
    psi_all = np.asarray(heading_deg_known, dtype=float)
    if psi_all.shape != (len(raw),):
        raise ValueError("one known heading per reading")
    flags_all = np.zeros(len(raw), dtype=bool) if flags is None else np.asarray(flags, dtype=bool).copy()
    if flags_all.shape != (len(raw),):
        raise ValueError("one flag per reading")
    bad_psi = ~np.isfinite(psi_all)
    s = _screen(np.where(bad_psi[:, None], np.nan, raw), raw.shape[1], flags_all, weights, limits,
                limits.min_points_2d)
    judge = s.judge
    usable = s.usable
    psi = np.radians(np.where(bad_psi, 0.0, psi_all))
    _points_gate(judge, int(usable.sum()), limits.min_points_2d, 2,
                 np.column_stack([np.cos(psi[usable]), np.sin(psi[usable])]), limits)
    judge.at_least("coverage", _circle_coverage(psi[usable]), limits.min_coverage_2d, Cause.PARTIAL_COVERAGE,
                   "the known angles leave a gap in the circle: step the turntable all the way round")
    v3 = s.v
    v = v3[:, :2]
    judge.at_most("still fraction", _still_fraction(v[usable]), limits.max_still_fraction, Cause.STILL_BOARD,
                  "many readings at different known angles are the same: the turntable or the board did not turn")
    design = np.column_stack([np.ones_like(psi), np.cos(psi), -np.sin(psi)])
    coef, inl = _robust_reference(design, v3, s, limits)
    n_usable = int(usable.sum())
    outliers = usable & ~inl
    _mark_outliers(s, outliers)
    _outlier_gate(s, outliers, n_usable, limits)
    judge.at_least("points kept", int(inl.sum()), limits.min_points_2d, Cause.TOO_FEW_POINTS,
                   "too few readings are left once the outliers are out")
    center = coef[0, :2]
    d = coef[1:, :2].T  # m - c = D @ (cos, -sin)
    _turn_plane_gates(judge, coef, limits, v3[inl], s.w[inl])
    det = float(np.linalg.det(d))
    if det <= 0:
        judge.refuse("axis handedness", det, 0.0, ">", Cause.AXES_MIRRORED,
                     "x and y appear swapped or mirrored, or the known angles run the wrong way")
    strength = math.sqrt(det)
    correction = np.linalg.inv(d) * strength
    corrected = (v[inl] - center) @ correction.T
    wk = s.w[inl]
    judge.at_most("residual", _residual_rms(corrected, strength, wk), limits.max_residual_rms, Cause.RESIDUAL,
                  "the kept readings do not follow the known angles: interference that changed, or angles that do "
                  "not belong to the readings")
    heading_err = wrap_deg(heading_deg(corrected[:, 0], corrected[:, 1]) - np.degrees(psi[inl]))
    judge.at_most("heading residual deg", float(np.sqrt(np.average(heading_err ** 2, weights=wk))),
                  limits.max_heading_residual_deg, Cause.ANGLES_DISAGREE,
                  "corrected headings miss the known angles: the angles do not belong to the readings, or the "
                  "stage slipped")
    _check_strength(judge, strength, expected_strength, kind, limits, unit)
    fitted = design[inl] @ coef[:, :2]
    resid = v[inl] - fitted
    dof = max(int(inl.sum()) - 3, 1)
    try:
        cov = np.linalg.inv((design[inl] * wk[:, None]).T @ design[inl])
        sigma_c = tuple(float(math.sqrt(cov[0, 0] * np.sum(wk * resid[:, k] ** 2) / dof)) for k in range(2))
    except np.linalg.LinAlgError:
        sigma_c = (float("nan"),) * 2
    excluded = s.excluded()
    return FitResult(Model.REFERENCE_ANGLE, tuple(float(x) for x in center),
                     tuple(tuple(float(x) for x in row) for row in correction), ((1.0, 0.0), (0.0, 1.0)), 0.0,
                     strength, _residual_rms(corrected, strength, wk),
                     float(judge.gates[[g.name for g in judge.gates].index("coverage")].value), int(inl.sum()),
                     len(excluded), sigma_c, tuple(judge.gates), (),
                     {"outlier_limit": _magnitude_outlier_limit(corrected, strength, limits), **_moved(limits)},
                     excluded)


def fit_ellipsoid(m: ArrayLike, *, flags: ArrayLike | None = None, weights: ArrayLike | None = None,
                  expected_strength: float | None = None, expected_kind: FieldKind | str | None = None,
                  limits: FitLimits = DEFAULT_LIMITS, refine: bool = True, unit: str | None = None,
                  time_s: ArrayLike | None = None, field_range: tuple[float, float] | None = None) -> FitResult:
    """3-D ellipsoid from a tumble: robust start, algebraic quadric, then refined geometrically (|A(m - c)| - 1).

    Outliers are set aside as in :func:`fit_ellipse`. A tumble measures the total field;
    an expected horizontal field needs gravity, so it is judged by :func:`fit_capture`
    after :func:`align_to_gravity` (``expected_kind="horizontal"`` is refused here).
    """
    kind = _kind(expected_kind, 3)
    if expected_strength is not None and kind is not FieldKind.TOTAL:
        raise ValueError("the horizontal field of a tumble needs the accelerometer: use fit_capture with accel_g")
    s = _screen(m, 3, flags, weights, limits, limits.min_points_3d)
    s.field_range = field_range
    fit, coverage = _quadric_model(s, limits, refine)
    fit, extra, drift_notes = _drift_step(s, fit, limits, time_s, unit)
    judge = s.judge
    m_unit, strength = _unit_det(fit.a)
    judge.at_most("residual", fit.residual_rms(s.v, s.w),
                  limits.max_residual_rms, Cause.RESIDUAL,
                  "the kept readings do not lie on one ellipsoid: interference that changed during the tumble")
    _axis_ratio_gate(judge, fit.a, limits)
    _check_strength(judge, strength, expected_strength, kind, limits, unit)
    notes = drift_notes + ("symmetric correction: a constant misalignment rotation remains unless resolved from the "
                           "accelerometer (align_to_gravity)",)
    return _result(Model.ELLIPSOID, s, fit.center, fit.a, fit.cov if refine else None, coverage, limits,
                   radial=fit.radial, extra=extra, notes=notes)


def fit_sphere(m: ArrayLike) -> tuple[np.ndarray, float]:
    """Plain sphere (hard iron only), for comparison: |m - c|^2 = r^2 by linear least squares."""
    v = np.asarray(m, dtype=float)
    design = np.column_stack([2 * v, np.ones(len(v))])
    coef, *_ = np.linalg.lstsq(design, np.sum(v * v, axis=1), rcond=None)
    center = coef[:-1]
    return center, float(math.sqrt(coef[-1] + center @ center))


def magnitude_spread(corrected: ArrayLike) -> float:
    """RMS spread of the corrected magnitudes relative to their mean."""
    n = np.linalg.norm(np.asarray(corrected, dtype=float), axis=1)
    return float(np.sqrt(np.mean((n / n.mean() - 1.0) ** 2)))


# --- accelerometer ------------------------------------------------------------------------------------

def accel_tilt_from_level(accel_level_g: ArrayLike) -> np.ndarray:
    """Rotation taking the accelerometer's level reading to (0, 0, -1): its tilt against the board.

    Only tilt is observable from a level capture; the accelerometer's yaw against the board
    stays (it shows as a heading offset).
    """
    a = np.mean(np.atleast_2d(np.asarray(accel_level_g, dtype=float)), axis=0)
    a = a / np.linalg.norm(a)
    target = np.array([0.0, 0.0, -1.0])
    axis = np.cross(a, target)
    s = float(np.linalg.norm(axis))
    c = float(a @ target)
    if s < 1e-15:
        return np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def _rotvec_matrix(w: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(w))
    if angle < 1e-15:
        return np.eye(3)
    k = w / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx)


def align_to_gravity(result: FitResult, m: ArrayLike, accel_g: ArrayLike,
                     accel_tilt: np.ndarray | None = None) -> FitResult:
    """Resolve the rotation a symmetric soft-iron matrix leaves, from the accelerometer.

    The angle between gravity and the earth field is the same in every attitude, so the
    rotation R must make d_i · R u_i constant over the tumble (u: corrected field, d: down
    from the accelerometer). Solved linearly for R and that constant, projected onto the
    rotations, then refined by Gauss-Newton on the rotation vector.
    """
    v = np.asarray(m, dtype=float)
    f = np.asarray(accel_g, dtype=float)
    if accel_tilt is not None:
        f = f @ np.asarray(accel_tilt).T
    # axis by axis ((3, n)): each product below one contiguous run, not a row of 3
    ft = np.ascontiguousarray(f.T)
    down = -ft / _column_norms(ft)
    u = np.array(result.matrix) @ (np.ascontiguousarray(v.T) - np.array(result.offset)[:, None])
    u /= result.field_strength
    rows = np.empty((10, u.shape[1]))  # d_i u_j (i, j = x, y, z), then -1: d . R u - k = 0 is linear in R and k
    for i in range(3):
        np.multiply(down[i], u, out=rows[3 * i:3 * i + 3])
    rows[9] = -1.0
    _, vecs = np.linalg.eigh(rows @ rows.T)  # the least-squares null vector: the normal matrix's smallest
    sol = vecs[:, 0]
    r0 = sol[:9].reshape(3, 3)
    uu, _, wt = np.linalg.svd(r0)
    rot = uu @ wt
    if np.linalg.det(rot) < 0:
        rot = -rot
        if np.linalg.det(rot) < 0:
            uu[:, -1] *= -1
            rot = uu @ wt
    # Gauss-Newton: residual d_i . R exp([w]) u_i - k
    k = float(np.mean(_column_dots(down, rot @ u)))
    jac = np.empty((4, u.shape[1]))
    jac[3] = -1.0
    for _ in range(20):
        ru = rot @ u
        r = _column_dots(down, ru) - k
        # d/dw of d . (R (I + [w]x) u) = d . (R [w]x u) = (R u x d) . w for left perturbation
        for i, (a, b) in enumerate(((1, 2), (2, 0), (0, 1))):
            np.multiply(ru[a], down[b], out=jac[i])
            jac[i] -= ru[b] * down[a]
        step = np.linalg.solve(jac @ jac.T, -(jac @ r))  # the normal equations: 4 x 4, the -1 column keeps them
        rot = _rotvec_matrix(step[:3]) @ rot  # well conditioned
        k += step[3]
        if np.max(np.abs(step)) < 1e-12:
            break
    dip_spread = float(np.std(np.degrees(np.arcsin(np.clip(_column_dots(down, rot @ u), -1, 1)))))
    dip_deg = math.degrees(math.asin(np.clip(k, -1, 1)))
    notes = result.notes[:-1] + (f"misalignment resolved from gravity: dip {dip_deg:.2f} deg, "
                                 f"spread {dip_spread:.3f} deg",)
    extra = dict(result.extra)
    extra["dip_deg"] = math.degrees(math.asin(float(np.clip(k, -1, 1))))
    extra["dip_spread_deg"] = dip_spread
    return replace(result, model=Model.ELLIPSOID_ALIGNED, rotation=tuple(tuple(float(x) for x in row) for row in rot),
                   notes=notes, extra=extra)


def fit_capture(m: ArrayLike, *, heading_deg_known: ArrayLike | None = None, accel_g: ArrayLike | None = None,
                flags: ArrayLike | None = None, weights: ArrayLike | None = None,
                expected_strength: float | None = None, expected_kind: FieldKind | str | None = None,
                limits: FitLimits = DEFAULT_LIMITS, unit: str | None = None,
                time_s: ArrayLike | None = None, field_range: tuple[float, float] | None = None) -> FitResult:
    """The model a capture's columns call for (the offline ``fit`` command's rule).

    known headings: reference-angle least squares on x, y (z, when there, checks the turn's
    plane); z with pitch and roll: ellipsoid aligned to gravity; z alone: ellipsoid; x and y
    alone: ellipse. ``expected_kind`` defaults to horizontal for a level turn and total for
    a tumble; the horizontal field of a tumble is judged after gravity gives the dip.
    """
    v = np.asarray(m, dtype=float)
    if v.ndim != 2 or v.shape[1] not in (2, 3):
        raise ValueError(f"readings must be an (n, 2) or (n, 3) array, not {v.shape}")
    dims = 2 if heading_deg_known is not None else v.shape[1]
    kind = _kind(expected_kind, dims)
    if heading_deg_known is not None:
        return fit_reference_angle(v, heading_deg_known, flags=flags, weights=weights,
                                   expected_strength=expected_strength, expected_kind=kind, limits=limits, unit=unit)
    if v.shape[1] == 3:
        horizontal = expected_strength is not None and kind is FieldKind.HORIZONTAL
        if horizontal and accel_g is None:
            raise ValueError("the horizontal field of a tumble needs the accelerometer (pitch_deg, roll_deg columns) "
                             "to split off the vertical; expect the total field instead")
        result = fit_ellipsoid(v, flags=flags, weights=weights, expected_strength=None if horizontal else
                               expected_strength, expected_kind=FieldKind.TOTAL, limits=limits, unit=unit,
                               time_s=time_s, field_range=field_range)
        if accel_g is not None and result.extra["drift"]["fitted"]:  # gravity against the drift-free readings
            v = v - np.outer(_tau(time_s, len(v))[0], result.extra["drift"]["walk"])
        if accel_g is not None:
            keep = np.ones(len(v), dtype=bool)
            keep[[i for i, _ in result.excluded]] = False
            result = align_to_gravity(result, v[keep], np.asarray(accel_g, dtype=float)[keep])
            if horizontal:
                judge = _Judge()
                judge.gates = list(result.gates)
                judge.excluded = result.excluded
                h = result.field_strength * math.cos(math.radians(result.extra["dip_deg"]))
                _check_strength(judge, h, expected_strength, FieldKind.HORIZONTAL, limits, unit)
                result = replace(result, gates=tuple(judge.gates), extra={**result.extra, "horizontal_field": h})
        return result
    return fit_ellipse(v, flags=flags, weights=weights, expected_strength=expected_strength, expected_kind=kind,
                       limits=limits, unit=unit, time_s=time_s, field_range=field_range)


def _rz(angle_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def align_heading_3d(result: FitResult, m_level: ArrayLike, accel_level: ArrayLike, reference_heading_deg: float,
                     accel_tilt: np.ndarray | None = None, limits: FitLimits = DEFAULT_LIMITS
                     ) -> tuple[FitResult, np.ndarray]:
    """The accelerometer's yaw against the board, from level readings at a known heading.

    After :func:`align_to_gravity` the field is in the accelerometer's frame; a level capture
    fixes that frame's tilt but not its yaw. A yaw shows as a heading offset that changes
    with tilt, so it is applied as a rotation about z to the field *and* the accelerometer
    (not as a constant offset). Returns the new result and the accelerometer alignment.
    """
    from bench.algorithms.tilt import tilt_compensated_heading_deg

    v = np.atleast_2d(np.asarray(m_level, dtype=float))
    f = np.atleast_2d(np.asarray(accel_level, dtype=float))
    gate = _Judge().at_least("reference readings", len(v), limits.min_reference_points,
                             Cause.TOO_FEW_REFERENCE_READINGS, "average at least 10 readings at the reference heading")
    tilt = np.eye(3) if accel_tilt is None else np.asarray(accel_tilt)
    u = result.apply(v)
    fa = f @ tilt.T

    def mean_error(yaw: float) -> float:
        rz = _rz(yaw)
        h = tilt_compensated_heading_deg(u @ rz.T, fa @ rz.T)
        d = np.radians(reference_heading_deg - h)
        return math.degrees(math.atan2(np.mean(np.sin(d)), np.mean(np.cos(d))))

    yaw = 0.0
    for _ in range(4):  # heading(Rz(yaw) v) moves one-for-one with yaw (sign found by the derivative)
        e0 = mean_error(yaw)
        slope = (mean_error(yaw + 0.01) - e0) / 0.01
        if abs(e0) < 1e-9 or slope == 0:
            break
        yaw -= e0 / slope
    rz = _rz(yaw)
    rotation = rz @ np.array(result.rotation)
    notes = result.notes + (f"accelerometer yaw {yaw:+.3f} deg from {len(v)} level readings at "
                            f"{reference_heading_deg:g} deg",)
    aligned = replace(result, rotation=tuple(tuple(float(x) for x in row) for row in rotation), heading_offset_deg=0.0,
                      gates=result.gates + (gate,), notes=notes, extra=dict(result.extra))
    return aligned, rz @ tilt


_DATACLASS_CODE.close()  # the last dataclass of this module is made
