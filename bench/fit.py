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
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .direction import heading_deg


class Model(enum.IntEnum):
    NONE = 0
    BIDIRECTIONAL = 1
    ELLIPSE = 2
    REFERENCE_ANGLE = 3
    ELLIPSOID = 4
    ELLIPSOID_ALIGNED = 5


@dataclass(frozen=True)
class Gate:
    name: str
    value: float
    threshold: float
    passed: bool
    rule: str  # e.g. ">=" or "<="

    def as_dict(self) -> dict:
        return {"name": self.name, "value": self.value, "threshold": self.threshold, "passed": self.passed,
                "rule": self.rule}


class FitRefused(ValueError):
    """The data cannot give a trustworthy calibration; ``gate`` says which check failed."""

    def __init__(self, gate: Gate, hint: str = "") -> None:
        self.gate = gate
        text = (f"fit refused: {gate.name} is {gate.value:.4g}, needs {gate.rule} {gate.threshold:.4g}"
                + (f" ({hint})" if hint else ""))
        super().__init__(text)


@dataclass(frozen=True)
class FitLimits:
    min_points_2d: int = 12
    min_points_3d: int = 30
    min_coverage_2d: float = 0.75  # of 10-degree sectors
    min_coverage_3d: float = 0.5  # of 50 directions within 35 degrees
    max_flagged_fraction: float = 0.1
    max_field_deviation: float = 0.15  # |found - expected| / expected
    min_reference_points: int = 10
    min_direction_spread_3d: float = 0.2  # 3 x smallest eigenvalue of the directions' scatter (sphere: 1)
    max_axis_ratio: float = 2.0  # longest / shortest axis of the fitted ellipse or ellipsoid


DEFAULT_LIMITS = FitLimits()


@dataclass(frozen=True)
class FitResult:
    model: Model
    offset: tuple[float, ...]
    matrix: tuple[tuple[float, ...], ...]
    rotation: tuple[tuple[float, ...], ...]
    heading_offset_deg: float
    field_strength: float
    residual_rms: float  # RMS of (|corrected| - strength) / strength
    coverage: float
    n_points: int
    n_excluded: int
    offset_sigma: tuple[float, ...]
    gates: tuple[Gate, ...]
    notes: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict)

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


# --- gates -------------------------------------------------------------------------------------

def _gate_min(name: str, value: float, threshold: float, hint: str = "") -> Gate:
    gate = Gate(name, float(value), float(threshold), bool(value >= threshold), ">=")
    if not gate.passed:
        raise FitRefused(gate, hint)
    return gate


def _gate_max(name: str, value: float, threshold: float, hint: str = "") -> Gate:
    gate = Gate(name, float(value), float(threshold), bool(value <= threshold), "<=")
    if not gate.passed:
        raise FitRefused(gate, hint)
    return gate


def _prepare(m: ArrayLike, dims: int, flags: ArrayLike | None, limits: FitLimits) -> tuple[np.ndarray, int, list[Gate]]:
    v = np.asarray(m, dtype=float)
    if v.ndim != 2 or v.shape[1] != dims:
        raise ValueError(f"readings must be an (n, {dims}) array, not {v.shape}")
    gates = []
    finite = np.all(np.isfinite(v), axis=1)
    flagged = np.zeros(len(v), dtype=bool) if flags is None else np.asarray(flags, dtype=bool)
    bad = flagged | ~finite
    fraction = float(bad.mean()) if len(v) else 0.0
    gates.append(_gate_max("flagged fraction", fraction, limits.max_flagged_fraction,
                           "saturated, unprompted-flip or non-finite samples; capture again away from magnets"))
    return v[~bad], int(bad.sum()), gates


def coverage_2d(points: np.ndarray, center: np.ndarray, sectors: int = 24) -> float:
    """Fraction of ``sectors`` equal sectors of the circle holding at least one point."""
    angles = np.degrees(np.arctan2(points[:, 1] - center[1], points[:, 0] - center[0])) % 360.0
    return float(len(np.unique((angles // (360.0 / sectors)).astype(int))) / sectors)


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    return np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])


SPHERE_DIRECTIONS = _fibonacci_sphere(50)


def coverage_3d(points: np.ndarray, center: np.ndarray, radius_deg: float = 35.0) -> float:
    """Fraction of 50 evenly spread directions with a point within ``radius_deg`` of them."""
    u = points - center
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    cosines = SPHERE_DIRECTIONS @ u.T
    return float(np.mean(np.max(cosines, axis=1) >= math.cos(math.radians(radius_deg))))


def missing_directions(points: np.ndarray, center: np.ndarray, radius_deg: float = 35.0) -> np.ndarray:
    """The directions of SPHERE_DIRECTIONS no point is near yet (for live coverage display)."""
    u = points - center
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    cosines = SPHERE_DIRECTIONS @ u.T
    return SPHERE_DIRECTIONS[np.max(cosines, axis=1) < math.cos(math.radians(radius_deg))]


def direction_spread(points: np.ndarray, center: np.ndarray) -> float:
    """3 x the smallest eigenvalue of the unit directions' scatter: 1 for a full sphere, 0 for a ring."""
    u = points - center
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    return float(3.0 * np.min(np.linalg.eigvalsh(u.T @ u / len(u))))


def _axis_ratio_gate(a: np.ndarray, limits: FitLimits) -> Gate:
    s = np.linalg.svd(a, compute_uv=False)
    return _gate_max("axis ratio", float(s.max() / s.min()), limits.max_axis_ratio,
                     "a distortion this strong is a magnet or steel nearby, or data that is not one rotation")


def _check_strength(found: float, expected: float | None, limits: FitLimits) -> list[Gate]:
    if expected is None:
        return []
    if not expected > 0:
        raise ValueError("expected field strength must be positive")
    deviation = abs(found - expected) / expected
    return [_gate_max("field strength deviation", deviation, limits.max_field_deviation,
                      f"found {found:.4g}, expected {expected:.4g}: interference, a wrong unit, or the wrong place")]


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


def _algebraic_quadric(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares quadric through the points; (centre, Q) with (m-c)^T Q (m-c) = 1."""
    n = v.shape[1]
    scale = float(np.max(np.abs(v))) or 1.0
    u = v / scale
    cols = []
    pairs = [(i, j) for i in range(n) for j in range(i, n)]
    for i, j in pairs:
        cols.append(u[:, i] * u[:, j] * (1.0 if i == j else 2.0))
    cols += [2.0 * u[:, i] for i in range(n)]
    design = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(design, np.ones(len(u)), rcond=None)
    q = np.zeros((n, n))
    for k, (i, j) in enumerate(pairs):
        q[i, j] = q[j, i] = coef[k]
    lin = coef[len(pairs):]
    center = -np.linalg.solve(q, lin)
    level = float(1.0 + center @ q @ center)  # the quadric's right-hand side, normalised to 1
    q = q / level
    if np.any(np.linalg.eigvalsh(q) <= 0):
        raise FitRefused(Gate("ellipsoid definiteness", float(np.min(np.linalg.eigvalsh(q))), 0.0, False, ">"),
                         "the points do not lie on an ellipse/ellipsoid: too little rotation, or mixed data")
    return center * scale, q / scale ** 2


def _sym_from_params(p: np.ndarray, n: int) -> np.ndarray:
    a = np.zeros((n, n))
    a[np.triu_indices(n)] = p
    return a + np.triu(a, 1).T


def refine_geometric(v: np.ndarray, center: np.ndarray, a: np.ndarray, iterations: int = 50
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on r_i = |A (m_i - c)| - 1 over symmetric A and c.

    Returns (centre, A, covariance of [c, upper(A)] in units of the residual variance).
    """
    n = v.shape[1]
    iu = np.triu_indices(n)
    params = np.concatenate([center, a[iu]])
    lam = 1e-3

    def residuals(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = p[:n]
        am = _sym_from_params(p[n:], n)
        d = v - c
        w = d @ am.T
        norm = np.linalg.norm(w, axis=1)
        r = norm - 1.0
        unit = w / norm[:, None]
        jac_c = -(unit @ am)  # d|w|/dc = -(w/|w|)^T A
        jac_a = []
        for i, j in zip(*iu):
            # dA/dA_ij is E_ij + E_ji (one entry on the diagonal)
            col = unit[:, i] * d[:, j]
            if i != j:
                col = col + unit[:, j] * d[:, i]
            jac_a.append(col)
        return r, np.column_stack([jac_c] + jac_a)

    r, jac = residuals(params)
    cost = float(r @ r)
    for _ in range(iterations):
        jtj = jac.T @ jac
        step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), -jac.T @ r)
        trial = params + step
        try:
            r_new, jac_new = residuals(trial)
        except FloatingPointError:
            lam *= 10
            continue
        cost_new = float(r_new @ r_new)
        if cost_new < cost:
            params, r, jac, cost = trial, r_new, jac_new, cost_new
            lam = max(lam / 10, 1e-12)
            if np.max(np.abs(step)) < 1e-12 * (1 + np.max(np.abs(params))):
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    dof = max(len(r) - len(params), 1)
    sigma2 = cost / dof
    try:
        cov = np.linalg.inv(jac.T @ jac) * sigma2
    except np.linalg.LinAlgError:
        cov = np.full((len(params), len(params)), np.nan)
    return params[:n], _sym_from_params(params[n:], n), cov


def _residual_rms(corrected: np.ndarray, strength: float) -> float:
    return float(np.sqrt(np.mean((np.linalg.norm(corrected, axis=1) / strength - 1.0) ** 2)))


def _result(model: Model, v: np.ndarray, center: np.ndarray, a_unit: np.ndarray, cov: np.ndarray | None,
            gates: list[Gate], excluded: int, coverage: float, expected: float | None, limits: FitLimits,
            rotation: np.ndarray | None = None, heading_offset: float = 0.0, notes: tuple[str, ...] = (),
            extra: dict | None = None) -> FitResult:
    m_unit, strength = _unit_det(a_unit)
    matrix = m_unit
    gates = gates + _check_strength(strength, expected, limits)
    rot = np.eye(len(center)) if rotation is None else rotation
    corrected = (v - center) @ matrix.T
    sigma = tuple(float(math.sqrt(max(cov[i, i], 0.0))) if cov is not None else float("nan")
                  for i in range(len(center)))
    return FitResult(model, tuple(float(x) for x in center), tuple(tuple(float(x) for x in row) for row in matrix),
                     tuple(tuple(float(x) for x in row) for row in rot), float(heading_offset), float(strength),
                     _residual_rms(corrected, strength), float(coverage), int(len(v)), int(excluded), sigma,
                     tuple(gates), notes, extra or {})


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


def fit_ellipse(m: ArrayLike, *, flags: ArrayLike | None = None, expected_strength: float | None = None,
                limits: FitLimits = DEFAULT_LIMITS) -> FitResult:
    """2-D ellipse from a free rotation: hard iron, soft iron, ΔS and β in one symmetric correction.

    An ellipse cannot see a constant rotation: heading_offset_deg stays 0 until
    :func:`align_heading` sets it from a reference.
    """
    v, excluded, gates = _prepare(m, 2, flags, limits)
    gates.append(_gate_min("points", len(v), limits.min_points_2d, "rotate the board through a full turn"))
    center, q = _algebraic_quadric(v)
    coverage = coverage_2d(v, center)
    gates.append(_gate_min("coverage", coverage, limits.min_coverage_2d,
                           "turn the board through the missing directions"))
    c, a, cov = refine_geometric(v, center, _sqrtm_spd(q))
    gates.append(_axis_ratio_gate(a, limits))
    return _result(Model.ELLIPSE, v, c, a, cov, gates, excluded, coverage_2d(v, c), expected_strength, limits,
                   notes=("a constant heading rotation is invisible to an ellipse: it is taken from a reference "
                          "heading (align_heading) or left at 0",))


def align_heading(result: FitResult, m: ArrayLike, reference_heading_deg: ArrayLike,
                  limits: FitLimits = DEFAULT_LIMITS) -> FitResult:
    """The constant rotation from readings at known headings (at least 10, averaged on the circle)."""
    v = np.atleast_2d(np.asarray(m, dtype=float))
    ref = np.atleast_1d(np.asarray(reference_heading_deg, dtype=float))
    if len(ref) == 1 and len(v) > 1:
        ref = np.full(len(v), ref[0])
    gate = _gate_min("reference readings", len(v), limits.min_reference_points,
                     "average at least 10 readings at the reference heading")
    c = result.apply(v)
    measured = heading_deg(c[:, 0], c[:, 1])
    delta = np.radians(ref - measured)
    offset = math.degrees(math.atan2(np.mean(np.sin(delta)), np.mean(np.cos(delta))))
    notes = result.notes + (f"heading rotation {offset:+.3f} deg from {len(v)} reference readings",)
    return FitResult(result.model, result.offset, result.matrix, result.rotation, offset, result.field_strength,
                     result.residual_rms, result.coverage, result.n_points, result.n_excluded, result.offset_sigma,
                     result.gates + (gate,), notes, dict(result.extra))


def fit_reference_angle(m: ArrayLike, heading_deg_known: ArrayLike, *, flags: ArrayLike | None = None,
                        expected_strength: float | None = None, limits: FitLimits = DEFAULT_LIMITS) -> FitResult:
    """Least squares of m = c + D (cos ψ, -sin ψ) at known headings: the full 2-D model, rotation included.

    The correction is D^-1 scaled to the field strength sqrt(|det D|); D need not be
    symmetric, so β, ΔS, soft iron and the mounting rotation all come out of one fit.
    """
    v, excluded, gates = _prepare(m, 2, flags, limits)
    psi_all = np.asarray(heading_deg_known, dtype=float)
    if psi_all.shape != (len(np.asarray(m)),):
        raise ValueError("one known heading per reading")
    keep = np.all(np.isfinite(np.asarray(m, dtype=float)), axis=1)
    if flags is not None:
        keep &= ~np.asarray(flags, dtype=bool)
    psi = np.radians(psi_all[keep])
    gates.append(_gate_min("points", len(v), limits.min_points_2d, "take readings at more turntable angles"))
    sectors = len(np.unique((np.round(np.degrees(psi) % 360, 6) // 15).astype(int))) / 24
    gates.append(_gate_min("coverage", sectors, limits.min_coverage_2d, "the known angles must span the circle"))
    design = np.column_stack([np.ones_like(psi), np.cos(psi), -np.sin(psi)])
    coef, res, *_ = np.linalg.lstsq(design, v, rcond=None)
    center = coef[0]
    d = coef[1:].T  # m - c = D @ (cos, -sin)
    det = float(np.linalg.det(d))
    if det <= 0:
        raise FitRefused(Gate("axis handedness", det, 0.0, False, ">"),
                         "x and y appear swapped or mirrored, or the known angles run the wrong way")
    strength = math.sqrt(det)
    correction = np.linalg.inv(d) * strength
    fitted = design @ coef
    resid = v - fitted
    dof = max(len(v) - 3, 1)
    cov = np.linalg.inv(design.T @ design)
    sigma = tuple(float(math.sqrt(cov[0, 0] * np.sum(resid[:, k] ** 2) / dof)) for k in range(2))
    corrected = (v - center) @ correction.T
    gates += _check_strength(strength, expected_strength, limits)
    return FitResult(Model.REFERENCE_ANGLE, tuple(float(x) for x in center),
                     tuple(tuple(float(x) for x in row) for row in correction), ((1.0, 0.0), (0.0, 1.0)), 0.0,
                     strength, _residual_rms(corrected, strength), float(sectors), len(v), excluded, sigma,
                     tuple(gates))


def fit_ellipsoid(m: ArrayLike, *, flags: ArrayLike | None = None, expected_strength: float | None = None,
                  limits: FitLimits = DEFAULT_LIMITS, refine: bool = True) -> FitResult:
    """3-D ellipsoid from a tumble: algebraic quadric, then refined geometrically (|A(m - c)| - 1)."""
    v, excluded, gates = _prepare(m, 3, flags, limits)
    gates.append(_gate_min("points", len(v), limits.min_points_3d, "tumble the board through more attitudes"))
    center, q = _algebraic_quadric(v)
    gates.append(_gate_min("direction spread", direction_spread(v, center), limits.min_direction_spread_3d,
                           "the readings lie near a plane: tilt the board, not only turn it"))
    coverage = coverage_3d(v, center)
    gates.append(_gate_min("coverage", coverage, limits.min_coverage_3d,
                           "tumble the board so every direction of the sphere is visited"))
    a = _sqrtm_spd(q)
    cov = None
    if refine:
        center, a, cov = refine_geometric(v, center, a)
    gates.append(_axis_ratio_gate(a, limits))
    return _result(Model.ELLIPSOID, v, center, a, cov, gates, excluded, coverage_3d(v, center), expected_strength,
                   limits, notes=("symmetric correction: a constant misalignment rotation remains unless resolved "
                                  "from the accelerometer (align_to_gravity)",))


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
    down = -f / np.linalg.norm(f, axis=1, keepdims=True)
    u = (v - np.array(result.offset)) @ np.array(result.matrix).T
    u = u / result.field_strength
    rows = np.column_stack([np.einsum("ij,ik->ijk", down, u).reshape(len(u), 9), -np.ones(len(u))])
    _, _, vt = np.linalg.svd(rows, full_matrices=False)
    sol = vt[-1]
    r0 = sol[:9].reshape(3, 3)
    uu, _, wt = np.linalg.svd(r0)
    rot = uu @ wt
    if np.linalg.det(rot) < 0:
        rot = -rot
        if np.linalg.det(rot) < 0:
            uu[:, -1] *= -1
            rot = uu @ wt
    # Gauss-Newton: residual d_i . R exp([w]) u_i - k
    k = float(np.mean(np.einsum("ij,ij->i", down, u @ rot.T)))
    for _ in range(20):
        ru = u @ rot.T
        r = np.einsum("ij,ij->i", down, ru) - k
        # d/dw of d . (R (I + [w]x) u) = d . (R [w]x u) = (R u x d) . w for left perturbation
        jac_w = np.cross(ru, down)
        jac = np.column_stack([jac_w, -np.ones(len(u))])
        step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        rot = _rotvec_matrix(step[:3]) @ rot
        k += step[3]
        if np.max(np.abs(step)) < 1e-12:
            break
    ru = u @ rot.T
    dip_spread = float(np.std(np.degrees(np.arcsin(np.clip(np.einsum("ij,ij->i", down, ru), -1, 1)))))
    dip_deg = math.degrees(math.asin(np.clip(k, -1, 1)))
    notes = result.notes[:-1] + (f"misalignment resolved from gravity: dip {dip_deg:.2f} deg, "
                                 f"spread {dip_spread:.3f} deg",)
    extra = dict(result.extra)
    extra["dip_deg"] = math.degrees(math.asin(float(np.clip(k, -1, 1))))
    extra["dip_spread_deg"] = dip_spread
    return FitResult(Model.ELLIPSOID_ALIGNED, result.offset, result.matrix,
                     tuple(tuple(float(x) for x in row) for row in rot), result.heading_offset_deg,
                     result.field_strength, result.residual_rms, result.coverage, result.n_points, result.n_excluded,
                     result.offset_sigma, result.gates, notes, extra)


def fit_capture(m: ArrayLike, *, heading_deg_known: ArrayLike | None = None, accel_g: ArrayLike | None = None,
                flags: ArrayLike | None = None, expected_strength: float | None = None,
                limits: FitLimits = DEFAULT_LIMITS) -> FitResult:
    """The model a capture's columns call for (the offline ``fit`` command's rule).

    known headings: reference-angle least squares on x, y; z with pitch and roll: ellipsoid
    aligned to gravity; z alone: ellipsoid; x and y alone: ellipse.
    """
    v = np.asarray(m, dtype=float)
    if heading_deg_known is not None:
        return fit_reference_angle(v[:, :2], heading_deg_known, flags=flags, expected_strength=expected_strength,
                                   limits=limits)
    if v.shape[1] == 3:
        result = fit_ellipsoid(v, flags=flags, expected_strength=expected_strength, limits=limits)
        if accel_g is not None:
            keep = np.all(np.isfinite(v), axis=1)
            if flags is not None:
                keep &= ~np.asarray(flags, dtype=bool)
            result = align_to_gravity(result, v[keep], np.asarray(accel_g, dtype=float)[keep])
        return result
    return fit_ellipse(v, flags=flags, expected_strength=expected_strength, limits=limits)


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
    from .tilt import tilt_compensated_heading_deg

    v = np.atleast_2d(np.asarray(m_level, dtype=float))
    f = np.atleast_2d(np.asarray(accel_level, dtype=float))
    gate = _gate_min("reference readings", len(v), limits.min_reference_points,
                     "average at least 10 readings at the reference heading")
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
    aligned = FitResult(result.model, result.offset, result.matrix,
                        tuple(tuple(float(x) for x in row) for row in rotation), 0.0, result.field_strength,
                        result.residual_rms, result.coverage, result.n_points, result.n_excluded,
                        result.offset_sigma, result.gates + (gate,), notes, dict(result.extra))
    return aligned, rz @ tilt
