"""Tilt (AN00022 §9): pitch and roll from the accelerometer, tilt compensation, tilt error.

Conventions: pitch θ nose-up positive, roll φ right-side-down positive, frame rotations
R1(φ) R2(θ) R3(ψ). A board at rest reads specific force f = R1 R2 (0, 0, -1)
= (sin θ, -sin φ cos θ, -cos φ cos θ) g.

The note's eq. 15 is not a rotation as printed: its two rows, (cos φ, -sin φ sin ρ,
-sin φ cos ρ) and (0, cos ρ, sin ρ), have the dot product -2 sin φ sin ρ cos ρ, not 0.
:func:`horizontal_components` is the correct de-rotation in this project's frame.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from bench.algorithms.direction import wrap_deg

if TYPE_CHECKING:  # numpy.typing costs a fresh process 2 ms; it is for the annotations only
    from numpy.typing import ArrayLike


def pitch_roll_deg(accel_g: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Pitch and roll from specific force along board x, y, z (last axis of ``accel_g``)."""
    f = np.asarray(accel_g, dtype=float)
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    pitch = np.degrees(np.arctan2(fx, np.hypot(fy, fz)))
    roll = np.degrees(np.arctan2(-fy, -fz))
    return pitch, roll


def horizontal_components(b: ArrayLike, pitch_deg: ArrayLike, roll_deg: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Xh = bx cos θ + by sin θ sin φ + bz sin θ cos φ;  Yh = by cos φ - bz sin φ.

    That is the first two rows of R2(θ)ᵀ R1(φ)ᵀ b: the field in the level frame that
    shares the board's heading.
    """
    v = np.asarray(b, dtype=float)
    bx, by, bz = v[..., 0], v[..., 1], v[..., 2]
    t = np.radians(pitch_deg)
    p = np.radians(roll_deg)
    xh = bx * np.cos(t) + by * np.sin(t) * np.sin(p) + bz * np.sin(t) * np.cos(p)
    yh = by * np.cos(p) - bz * np.sin(p)
    return xh, yh


def tilt_compensated_heading_deg(b: ArrayLike, accel_g: ArrayLike) -> np.ndarray:
    """Heading from a three-axis field and the accelerometer: atan2(-Yh, Xh), 0..360."""
    pitch, roll = pitch_roll_deg(accel_g)
    xh, yh = horizontal_components(b, pitch, roll)
    return np.degrees(np.arctan2(-yh, xh)) % 360.0


def tilt_error_eq14_deg(tilt_deg: ArrayLike, inclination_deg: float) -> np.ndarray:
    """Eq. 14: the error of an uncompensated compass rolled by τ about its heading axis,
    ε = atan(tan δ · sin τ) (the note's geometry: heading 0° or 180°)."""
    return np.degrees(np.arctan(np.tan(np.radians(inclination_deg)) * np.sin(np.radians(tilt_deg))))


def _uncompensated_error_deg(heading: np.ndarray, pitch: np.ndarray, roll: np.ndarray,
                             inclination_deg: float) -> np.ndarray:
    """Heading error of atan2(-by, bx) for a board at (heading, pitch, roll), vectorised."""
    d = np.radians(inclination_deg)
    h = np.array([np.cos(d), 0.0, np.sin(d)])
    psi, th, ph = np.radians(heading), np.radians(pitch), np.radians(roll)
    # b = R1(φ) R2(θ) R3(ψ) h, written out for a field with no east component
    n, z = h[0], h[2]
    r3 = np.stack([n * np.cos(psi), -n * np.sin(psi), np.full_like(psi, z)])
    r2 = np.stack([np.cos(th) * r3[0] - np.sin(th) * r3[2], r3[1], np.sin(th) * r3[0] + np.cos(th) * r3[2]])
    bx = r2[0]
    by = np.cos(ph) * r2[1] + np.sin(ph) * r2[2]
    measured = np.degrees(np.arctan2(-by, bx))
    return wrap_deg(measured - heading)


def tilt_error_worst_deg(tilt_deg: float, inclination_deg: float, steps: int = 721) -> float:
    """Largest uncompensated heading error over every heading and tilt direction, computed.

    A tilt of τ in direction γ is pitch θ and roll φ with cos θ cos φ = cos τ (the angle
    between the board's z axis and the vertical), θ = asin(sin τ cos γ).
    """
    tau = np.radians(tilt_deg)
    gamma = np.linspace(0.0, 2 * np.pi, steps)
    psi = np.linspace(0.0, 360.0, steps)
    g, p = np.meshgrid(gamma, psi)
    theta = np.arcsin(np.sin(tau) * np.cos(g))
    phi = np.arctan2(np.sin(tau) * np.sin(g), np.cos(tau))  # so that cos θ cos φ = cos τ
    err = _uncompensated_error_deg(p, np.degrees(theta), np.degrees(phi), inclination_deg)
    return float(np.max(np.abs(err)))
