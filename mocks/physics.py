"""Forward physics of a KMZ52 compass board: field at the board, bridges, front end, ADC.

Runs forward only: from the true parameters and the environment to ADC codes. Nothing
here estimates anything; the host's algorithms live in bench/ and never see this.

Conventions (README "Conventions"): board frame x forward, y right, z down; passive
rotations R3(heading), R2(pitch), R1(roll); h_b = W R1 R2 R3 (H_north, 0, H_down) + h_hard.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from firmware_protocol import precompiled

from .config_types import MockConfig

if TYPE_CHECKING:
    from firmware_protocol.clock import Clock

AXIS_NAMES = ("x", "y", "z")
REFERENCE_TEMPERATURE_C = 25.0


def r1(phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def r2(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def r3(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def attitude_matrix(heading_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Earth (north, east, down) to board frame: R1(roll) R2(pitch) R3(heading)."""
    return r1(math.radians(roll_deg)) @ r2(math.radians(pitch_deg)) @ r3(math.radians(heading_deg))


def small_rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation by small angles (radians) about x, y, z, built exactly (Rodrigues)."""
    v = np.array([rx, ry, rz])
    angle = float(np.linalg.norm(v))
    if angle == 0.0:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx)


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass(frozen=True)
class TrueParameters:
    """What the simulated board really is; `compass-bench mock --describe` prints this."""

    serial_number: str
    axes: str
    accelerometer: bool
    supply_v: float
    adc_bits: int
    adc_full_scale_v: float
    dac_bits: int
    dac_full_scale_ma: float
    coil_field_factor_a_per_m_per_ma: tuple[float, float, float]
    coil_tempco_pct_per_k: tuple[float, float, float]  # per coil
    preamp_gain: tuple[float, float, float]
    sensitivity_mv_per_v_per_ka_per_m: tuple[float, float, float]  # at 25 degC
    sensitivity_tempco_pct_per_k: tuple[float, float, float]  # per axis
    offset_mv_per_v: tuple[float, float, float]  # at 25 degC
    offset_drift_uv_per_v_per_k: tuple[float, float, float]
    beta_deg: float
    delta_s_pct: float
    sensor_directions: tuple[tuple[float, float, float], ...]  # unit vectors, board frame
    accel_alignment: tuple[tuple[float, float, float], ...]  # matrix, board frame to accelerometer
    hard_iron_a_per_m: tuple[float, float, float]
    soft_iron: tuple[tuple[float, float, float], ...]
    noise_a_per_m: float
    accel_noise_g: float
    linear_range_a_per_m: float
    saturation_a_per_m: float
    upset_field_a_per_m: float
    hysteresis_a_per_m: float
    conversion_time_us: int
    flip_settle_us: int
    flip_current_a: float
    flip_coil_ok: bool

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def characterisation_keys(self, nominal_gain: float) -> dict[str, Any]:
        """The truth under the key names `compass-bench characterise` reports, so one holds against the other."""
        out: dict[str, Any] = {}
        for i, name in enumerate(AXIS_NAMES[: self.n_axes]):
            out[f"offset_{name}_mv_per_v"] = self.offset_mv_per_v[i]
            out[f"offset_drift_{name}_uv_per_v_per_k"] = self.offset_drift_uv_per_v_per_k[i]
            out[f"bridge_to_adc_{name}_mv_per_v_per_ka_per_m"] = \
                self.sensitivity_mv_per_v_per_ka_per_m[i] * self.preamp_gain[i] / nominal_gain
            out[f"noise_{name}_a_per_m"] = self.noise_a_per_m
            out[f"sensitivity_tempco_{name}_pct_per_k"] = self.sensitivity_tempco_pct_per_k[i]
            if self.coil_field_factor_a_per_m_per_ma[i] > 0:
                out[f"coil_tempco_{name}_pct_per_k"] = self.coil_tempco_pct_per_k[i]
        out["sensitivity_tempco_pct_per_k"] = float(np.mean(self.sensitivity_tempco_pct_per_k[: self.n_axes]))
        out["beta_deg"] = self.beta_deg
        s_y, s_x = out["bridge_to_adc_y_mv_per_v_per_ka_per_m"], out["bridge_to_adc_x_mv_per_v_per_ka_per_m"]
        out["delta_s_pct"] = (s_y / s_x - 1.0) * 100.0
        out.update(self._rotation_truth(s_x, s_y))
        return out

    def _rotation_truth(self, s_x: float, s_y: float) -> dict[str, float]:
        """What a level rotation sees: each sensor's direction behind the soft iron W (it senses
        d . W h = (W^T d) . h), only the horizontal part turning with the heading."""
        w = np.array(self.soft_iron)
        e_x, e_y = (w.T @ np.array(self.sensor_directions[0]))[:2], (w.T @ np.array(self.sensor_directions[1]))[:2]
        cos_angle = float(e_x @ e_y / np.linalg.norm(e_x) / np.linalg.norm(e_y))
        ratio = float(s_y * np.linalg.norm(e_y) / (s_x * np.linalg.norm(e_x)))
        return {"beta_incl_soft_iron_deg": 90.0 - math.degrees(math.acos(cos_angle)),
                "rotation_delta_s_incl_soft_iron_pct": (ratio - 1.0) * 100.0,
                "soft_iron_delta_s_pct": (ratio / (s_y / s_x) - 1.0) * 100.0}

    @property
    def n_axes(self) -> int:
        return len(self.axes)


def _draw(rng: np.random.Generator, tol: float, limit: bool) -> float:
    """A value within +/-tol (uniform) or at +/-tol (limit, random sign)."""
    if tol == 0.0:
        return 0.0
    if limit:
        return float(tol if rng.random() < 0.5 else -tol)
    return float(rng.uniform(-tol, tol))


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _vec3(v: Any) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def _mat3(a: Any) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]:
    return _vec3(a[0]), _vec3(a[1]), _vec3(a[2])


def _per_axis(config: MockConfig, pattern: str) -> tuple[float, float, float]:
    """The x, y, z values of a per-axis key family, e.g. ``offset_{}_mv_per_v``."""
    keys = cast(dict[str, float], config)  # the names are built, so the TypedDict cannot check them here
    x, y, z = (float(keys[pattern.format(a)]) for a in AXIS_NAMES)
    return x, y, z


def draw_parameters(config: MockConfig) -> TrueParameters:
    """Draw one board from a configuration; the same seed always gives the same board."""
    rng = np.random.default_rng([config["seed"], 0x4B4D5A])  # parameters: a stream of their own
    limit = config["draw"] == "limit"

    def pick(explicit: float, tol: float) -> float:
        drawn = _draw(rng, tol, limit)  # always draw, so other values do not move with overrides
        return drawn if math.isnan(explicit) else float(explicit)

    ox, oy, oz = (pick(v, config["offset_tol_mv_per_v"]) for v in _per_axis(config, "offset_{}_mv_per_v"))
    offsets = (ox, oy, oz)
    dx, dy, dz = (_draw(rng, config["offset_drift_tol_uv_per_v_per_k"], limit) for _ in AXIS_NAMES)
    drifts = (dx, dy, dz)
    beta = pick(config["beta_deg"], config["beta_tol_deg"])
    delta_s = pick(config["delta_s_pct"], config["delta_s_tol_pct"])
    gains = _vec3([config["preamp_gain"] * (1 + _draw(rng, config["gain_tol_pct"], limit) / 100)
                   for _ in AXIS_NAMES])
    s0 = config["sensitivity_mv_per_v_per_ka_per_m"]
    z_delta_s = _draw(rng, config["delta_s_tol_pct"], limit)
    sens = (s0, s0 * (1 + delta_s / 100), s0 * (1 + z_delta_s / 100))

    mis = math.radians(config["misalignment_tol_deg"])
    z_rot = small_rotation(_draw(rng, mis, limit), _draw(rng, mis, limit), 0.0)
    accel_rot = small_rotation(_draw(rng, mis, limit), _draw(rng, mis, limit), _draw(rng, mis, limit))
    b = math.radians(beta)
    directions = (
        (1.0, 0.0, 0.0),
        (math.sin(b), math.cos(b), 0.0),
        _vec3(z_rot @ np.array([0.0, 0.0, 1.0])),
    )

    horizontal = config["earth_field_a_per_m"] * math.cos(math.radians(config["inclination_deg"]))
    hard_mag = config["hard_iron_tol_pct"] / 100 * horizontal
    if limit:
        hard = _unit_vector(rng) * hard_mag
    else:
        hard = _unit_vector(rng) * hard_mag * rng.random() ** (1 / 3)
    given = _per_axis(config, "hard_iron_{}_a_per_m")
    hard_a_per_m = _vec3([float(hard[i]) if math.isnan(v) else pick(v, 0.0) for i, v in enumerate(given)])
    soft_tol = config["soft_iron_tol_pct"] / 100
    m = rng.uniform(-1, 1, size=(3, 3))
    m = (m + m.T) / 2
    norm = np.abs(m).max()
    if norm > 0 and soft_tol > 0:
        scale = soft_tol if limit else soft_tol * rng.random()
        soft = np.eye(3) + m / norm * scale
    else:
        soft = np.eye(3)

    # temperature coefficients: a stream of their own, so the boards drawn before they existed stay the same
    trng = np.random.default_rng([config["seed"], 0x4B4D5A, 0x7C])
    def tempcos(nominal: float, tol: float) -> tuple[float, float, float]:
        x, y, z = (nominal + _draw(trng, tol, limit) for _ in AXIS_NAMES)
        return (x, y, z)

    s_tempcos = tempcos(config["sensitivity_tempco_pct_per_k"], config["sensitivity_tempco_tol_pct_per_k"])
    c_tempcos = tempcos(config["coil_tempco_pct_per_k"], config["coil_tempco_tol_pct_per_k"])

    serial = config["serial_number"] or f"SIM-{config['seed'] & 0xFFFFFFFF:08X}"
    k = config["coil_field_factor_a_per_m_per_ma"]
    return TrueParameters(
        serial_number=serial,
        axes=config["axes"],
        accelerometer=config["accelerometer"],
        supply_v=config["supply_v"],
        adc_bits=config["adc_bits"],
        adc_full_scale_v=config["adc_full_scale_v"],
        dac_bits=config["dac_bits"],
        dac_full_scale_ma=config["dac_full_scale_ma"],
        coil_field_factor_a_per_m_per_ma=(k, k, k if config["axes"] == "xyz" else 0.0),
        coil_tempco_pct_per_k=c_tempcos,
        preamp_gain=gains,
        sensitivity_mv_per_v_per_ka_per_m=sens,
        sensitivity_tempco_pct_per_k=s_tempcos,
        offset_mv_per_v=offsets,
        offset_drift_uv_per_v_per_k=drifts,
        beta_deg=beta,
        delta_s_pct=delta_s,
        sensor_directions=directions,
        accel_alignment=_mat3(accel_rot),
        hard_iron_a_per_m=hard_a_per_m,
        soft_iron=_mat3(soft),
        noise_a_per_m=config["noise_a_per_m"],
        accel_noise_g=config["accel_noise_g"],
        linear_range_a_per_m=config["linear_range_a_per_m"],
        saturation_a_per_m=max(config["saturation_a_per_m"], config["linear_range_a_per_m"] * 1.0001),
        upset_field_a_per_m=config["upset_field_a_per_m"],
        hysteresis_a_per_m=config["hysteresis_a_per_m"],
        conversion_time_us=config["conversion_time_us"],
        flip_settle_us=config["flip_settle_us"],
        flip_current_a=config["flip_current_a"],
        flip_coil_ok=config["flip_coil"] == "ok",
    )


class HeadingTimeline:
    """The headings set from outside (a control endpoint's ``set heading_deg``) and when: a stream sample
    the simulation computes after the fact sees the heading that stood when it was taken, not a later one
    (a turntable in another process sends its angle as it turns: ``mock --grbl-for``)."""

    def __init__(self, before_deg: float, keep: int = 512) -> None:
        self.before_deg = before_deg  # the heading before the first set kept
        self.keep = keep
        self.times: list[float] = []
        self.headings: list[float] = []

    def add(self, t: float, heading_deg: float) -> None:
        if len(self.times) >= self.keep:  # the oldest go: a sample is never computed that late
            self.before_deg = self.headings[self.keep // 2 - 1]
            del self.times[:self.keep // 2], self.headings[:self.keep // 2]
        self.times.append(t)
        self.headings.append(heading_deg)

    def __call__(self, t: float) -> float:
        at = bisect.bisect_right(self.times, t)
        return self.headings[at - 1] if at else self.before_deg


@dataclass
class Environment:
    """What the board is exposed to; changed at run time through the control interface."""

    heading_deg: float
    pitch_deg: float
    roll_deg: float
    temperature_c: float
    magnet_a_per_m: float
    earth_field_a_per_m: float
    inclination_deg: float
    declination_deg: float
    sensitivity_scale: float = 1.0  # multiplies every bridge sensitivity (ageing, a test's lever)
    temperature_ramp_c_per_s: float = 0.0
    ramp_start_s: float | None = None
    clock: Clock | None = None
    field_override_a_per_m: tuple[float, float, float] | None = None  # board-frame field, replaces all
    # a turntable that moves the board continuously: its physical heading at a time (None: heading_deg stands)
    heading_motion: Callable[[float], float] | None = None
    sample_time_s: float | None = None  # the time a stream sample is taken at (None: now)

    @classmethod
    def from_config(cls, config: MockConfig) -> Environment:
        env = cls(heading_deg=config["heading_deg"], pitch_deg=config["pitch_deg"], roll_deg=config["roll_deg"],
                  temperature_c=config["temperature_c"], magnet_a_per_m=config["magnet_a_per_m"],
                  earth_field_a_per_m=config["earth_field_a_per_m"], inclination_deg=config["inclination_deg"],
                  declination_deg=config["declination_deg"])
        env.temperature_ramp_c_per_s = config["temperature_ramp_c_per_s"]
        return env

    def heading_now_deg(self) -> float:
        """The heading at the moment the sensor is read: a moving table's at that very time, else heading_deg."""
        if self.heading_motion is None:
            return self.heading_deg
        t = self.sample_time_s if self.sample_time_s is not None else (
            self.clock.monotonic() if self.clock is not None else None)
        return self.heading_deg if t is None else float(self.heading_motion(t))

    def now_temperature_c(self) -> float:
        """The board's temperature now: the set value, plus the ramp since the start if there is one."""
        if not self.temperature_ramp_c_per_s or self.clock is None:
            return self.temperature_c
        now = self.clock.monotonic()
        if self.ramp_start_s is None:
            self.ramp_start_s = now
        return self.temperature_c + self.temperature_ramp_c_per_s * (now - self.ramp_start_s)


_DATACLASS_CODE.close()  # the last dataclass of this module is made


MAGNET_DIRECTION = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
EASY_AXES = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])  # magnetisation axis per sensor


class SensorModel:
    """The analogue chain of the board: external field to ADC codes, with state.

    State: the magnetisation of each sensor (+1 after SET, -1 after RESET), the
    compensation DAC codes, and the hysteresis residue left by a strong field.
    """

    def __init__(self, params: TrueParameters, env: Environment, noise_rng: np.random.Generator) -> None:
        self.p = params
        self.env = env
        self.rng = noise_rng
        self.magnetisation = np.ones(3)
        self.dac_codes = [0, 0, 0]
        self.residue_a_per_m = np.zeros(3)
        self.conversions = 0  # conversion calls, for the upset_flip_after fault
        self.upset_at = 0
        self._directions = np.array(params.sensor_directions)
        self._soft = np.array(params.soft_iron)
        self._hard = np.array(params.hard_iron_a_per_m)
        self._accel = np.array(params.accel_alignment)

    # --- field --------------------------------------------------------------------------
    def earth_field_ned(self) -> np.ndarray:
        inc = math.radians(self.env.inclination_deg)
        h = self.env.earth_field_a_per_m
        return np.array([h * math.cos(inc), 0.0, h * math.sin(inc)])

    def attitude(self) -> np.ndarray:
        return attitude_matrix(self.env.heading_now_deg(), self.env.pitch_deg, self.env.roll_deg)

    def field_at_board(self) -> np.ndarray:
        """External field in the board frame, A/m (earth through soft iron, plus hard iron, magnet)."""
        if self.env.field_override_a_per_m is not None:
            return np.array(self.env.field_override_a_per_m, dtype=float)
        h = self._soft @ (self.attitude() @ self.earth_field_ned()) + self._hard
        return h + MAGNET_DIRECTION * self.env.magnet_a_per_m

    def coil_current_ma(self, axis: int) -> float:
        return self.dac_codes[axis] / float(1 << (self.p.dac_bits - 1)) * self.p.dac_full_scale_ma

    def coil_field_factor(self, axis: int) -> float:
        dt = self.env.now_temperature_c() - REFERENCE_TEMPERATURE_C
        return self.p.coil_field_factor_a_per_m_per_ma[axis] * (1 + self.p.coil_tempco_pct_per_k[axis] / 100 * dt)

    def sensed_field(self, axis: int, at_board: np.ndarray | None = None) -> float:
        """Field along a sensor's sensitive axis, coil field included, noise excluded (``at_board``: the field at
        the board this instant, when the caller has it already)."""
        external = float(self._directions[axis] @ (self.field_at_board() if at_board is None else at_board))
        return external + self.coil_field_factor(axis) * self.coil_current_ma(axis)

    def _saturate(self, h: np.ndarray) -> np.ndarray:
        """Linear up to the applicable range, then a smooth approach to saturation."""
        lin, sat = self.p.linear_range_a_per_m, self.p.saturation_a_per_m
        span = sat - lin
        magnitude = np.abs(h)
        compressed = lin + span * np.tanh((magnitude - lin) / span)
        return np.where(magnitude <= lin, h, np.copysign(compressed, h))

    # --- flips ---------------------------------------------------------------------------
    def flip(self, sign: int) -> None:
        if not self.p.flip_coil_ok:
            return
        self.magnetisation[:] = sign
        self.residue_a_per_m[:] = 0.0

    def _check_upset(self, h: np.ndarray) -> None:
        for axis in range(3):
            along = float(EASY_AXES[axis] @ h) * self.magnetisation[axis]
            if along < -self.p.upset_field_a_per_m:
                self.magnetisation[axis] = -self.magnetisation[axis]

    # --- conversion ----------------------------------------------------------------------
    def bridge_mv_per_v(self, axis: int, sensed_a_per_m: np.ndarray) -> np.ndarray:
        dt = self.env.now_temperature_c() - REFERENCE_TEMPERATURE_C
        s = self.p.sensitivity_mv_per_v_per_ka_per_m[axis] * self.env.sensitivity_scale * \
            (1 + self.p.sensitivity_tempco_pct_per_k[axis] / 100 * dt)
        offset = self.p.offset_mv_per_v[axis] + self.p.offset_drift_uv_per_v_per_k[axis] / 1000 * dt
        return self.magnetisation[axis] * s * self._saturate(sensed_a_per_m) / 1000.0 + offset

    def convert(self, axes: tuple[int, ...], count: int) -> tuple[list[int], int]:
        """Sum of ``count`` conversions per axis, and the mask of axes that clipped."""
        at_board = self.field_at_board()  # one instant: the same field for the upset check and every axis
        self._check_upset(at_board)
        self.conversions += 1
        if self.upset_at and self.conversions == self.upset_at:
            self.magnetisation[0] = -self.magnetisation[0]  # a disturbing field pulse, between flips
        top = (1 << (self.p.adc_bits - 1)) - 1
        bottom = -(1 << (self.p.adc_bits - 1))
        lsb = self.p.adc_full_scale_v / float(1 << (self.p.adc_bits - 1))
        sums: list[int] = []
        clipped = 0
        for axis in axes:
            h = self.sensed_field(axis, at_board)
            if abs(h) > self.p.linear_range_a_per_m and self.p.hysteresis_a_per_m > 0:
                self.residue_a_per_m[axis] = math.copysign(self.p.hysteresis_a_per_m, h)
            h += self.residue_a_per_m[axis]
            if count == 1:  # a stream sample: the same arithmetic on one float, without numpy's per-call cost
                code = self._one_code(axis, h, lsb)
                clipped |= (1 << axis) if not bottom <= code <= top else 0
                sums.append(min(max(code, bottom), top))
                continue
            codes = self.codes(axis, h, count, lsb)
            if np.any(codes > top) or np.any(codes < bottom):
                clipped |= 1 << axis
            sums.append(int(np.clip(codes, bottom, top).astype(np.int64).sum()))
        return sums, clipped

    def codes(self, axis: int, h: float, count: int, lsb: float) -> np.ndarray:
        """``count`` conversions' unclipped ADC codes of one axis at sensed field ``h`` (A/m), each with its own
        noise draw, as floats (np.rint); what convert() sums for an averaged reading."""
        if self.p.noise_a_per_m > 0:
            fields = h + self.rng.normal(0.0, self.p.noise_a_per_m, size=count)
        else:
            fields = np.full(count, h)
        volts = self.bridge_mv_per_v(axis, fields) * self.p.supply_v / 1000.0 * self.p.preamp_gain[axis]
        return np.rint(volts / lsb)

    def _one_code(self, axis: int, h: float, lsb: float) -> int:
        """One conversion's unclipped ADC code: convert()'s array arithmetic in the same order on one float (the
        same noise draw, rounding half to even as np.rint), the saturating curve through numpy as there."""
        field = h + self.rng.normal(0.0, self.p.noise_a_per_m) if self.p.noise_a_per_m > 0 else h
        if abs(field) > self.p.linear_range_a_per_m:
            return int(np.rint(self.bridge_mv_per_v(axis, np.array([field])) * self.p.supply_v / 1000.0
                               * self.p.preamp_gain[axis] / lsb)[0])
        dt = self.env.now_temperature_c() - REFERENCE_TEMPERATURE_C
        s = self.p.sensitivity_mv_per_v_per_ka_per_m[axis] * self.env.sensitivity_scale * \
            (1 + self.p.sensitivity_tempco_pct_per_k[axis] / 100 * dt)
        offset = self.p.offset_mv_per_v[axis] + self.p.offset_drift_uv_per_v_per_k[axis] / 1000 * dt
        mv_per_v = self.magnetisation[axis] * s * field / 1000.0 + offset
        code = float(mv_per_v * self.p.supply_v / 1000.0 * self.p.preamp_gain[axis] / lsb)
        return round(code) if math.isfinite(code) else -(1 << 62) if not code > 0 else 1 << 62  # clips, as np.clip

    def accelerometer_g(self) -> np.ndarray:
        f = self._accel @ (self.attitude() @ np.array([0.0, 0.0, -1.0]))
        if self.p.accel_noise_g > 0:
            f = f + self.rng.normal(0.0, self.p.accel_noise_g, size=3)
        return f
