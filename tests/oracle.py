"""Expected values for the tests, written out from the application note AN00022 and PROTOCOL.md.

This is the tests' own reading of the data-sheet chain, field -> bridge -> pre-amplifier -> ADC
code, and of the coil and flip conventions. It imports nothing from ``mocks/`` or ``bench/``:
a test takes its expected value from here (or from a literal computed by hand in the test),
with the simulated board's true parameters as the inputs, and the board's answer, read
through the real driver, as what it checks. The true parameters come from the simulator's
public truth: the control command ``describe`` (what ``compass-bench mock --describe``
prints under "parameters") and ``truth`` for the field along each sensor (PROTOCOL.md §8).

The chain, step by step, with where each step is written:

1. Bridge output.  AN00022 Table 1 and its footnote 1: "the sensor delivers 16 mV per V
   supply voltage and per kA/m field strength", so  V_bridge = S * V_cc * H / 1000  (mV, with
   S in (mV/V)/(kA/m), V_cc in V, H in A/m).  Section 5.1 checks it: 16 (mV/V)/(kA/m) at 5 V
   is 80 mV/(kA/m), and 15 A/m gives 1.2 mV.
2. Bridge offset.  Table 1 footnote 2: "the maximum offset voltage is +/-1.5 mV per V supply
   voltage", so  V_off = offset * V_cc  (mV); section 5.1: offset drift in uV/(V K), so the
   offset at T is offset + drift * (T - 25 degC) / 1000 (mV/V).
3. Sensitivity over temperature.  Section 5.5.7: the KMZ52's sensitivity drifts by typ.
   0.31 %/K (it falls as the sensor warms, Figure 13); linear about 25 degC.
4. Pre-amplifier.  Section 5.5.3: the flipped sensor signal is amplified by R4/R_bridge
   (about 100); eq. (10) with the synchronous rectifier's gain 1 and R22/R10 = 1 (an ADC,
   not block 5, follows it): V_adc = V_bridge * gain.
5. ADC code.  PROTOCOL.md §4.2: "An ADC code c stands for c * adc_full_scale_v /
   2^(adc_bits-1) volts at the ADC input, that is the bridge output times the preamp gain."
6. Flips.  Eq. (4) and (5), with the sign of PROTOCOL.md §10: after SET the bridge reads
   +S*H + V_off, after RESET -S*H + V_off; so SET = offset + signal, RESET = offset - signal.
7. Compensation coil.  Eq. (9) and PROTOCOL.md §10: H_coil = code / 2^(dac_bits-1) *
   dac_full_scale_ma * field_factor (A/m), adding to the field along +axis; the field factor
   drifts by 0.01 %/K (section 5.5.7).

The host (bench/) converts codes to A/m with the nominal figures only: Table 1's typical
sensitivity and the gain and supply the board reports in IDENTIFY. `host_field_a_per_m`
says what a reading must therefore show for a board whose true figures differ.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

TABLE1_SENSITIVITY_MV_PER_V_PER_KA_PER_M = 16.0  # AN00022 Table 1, KMZ52 typ. sensitivity
REFERENCE_TEMPERATURE_C = 25.0  # Table 1 figures are at 25 degC (section 5.1)


# --- the chain, one step per function ------------------------------------------------------------

def bridge_output_mv(sensitivity_mv_per_v_per_ka_per_m: float, supply_v: float, field_a_per_m: float) -> float:
    """Step 1, Table 1 footnote 1: mV = (mV/V)/(kA/m) * V * kA/m."""
    field_ka_per_m = field_a_per_m / 1000.0
    return sensitivity_mv_per_v_per_ka_per_m * supply_v * field_ka_per_m


def bridge_offset_mv(offset_mv_per_v: float, supply_v: float) -> float:
    """Step 2, Table 1 footnote 2: mV = mV/V * V."""
    return offset_mv_per_v * supply_v


def offset_at_mv_per_v(offset_mv_per_v: float, drift_uv_per_v_per_k: float, temperature_c: float) -> float:
    """Step 2, section 5.1: the offset drifts by drift uV/V per kelvin from its 25 degC value."""
    return offset_mv_per_v + drift_uv_per_v_per_k / 1000.0 * (temperature_c - REFERENCE_TEMPERATURE_C)


def sensitivity_at(sensitivity_25c: float, tempco_pct_per_k: float, temperature_c: float) -> float:
    """Step 3, section 5.5.7: linear in temperature about 25 degC."""
    return sensitivity_25c * (1.0 + tempco_pct_per_k / 100.0 * (temperature_c - REFERENCE_TEMPERATURE_C))


def adc_volts_per_code(adc_full_scale_v: float, adc_bits: int) -> float:
    """Step 5, PROTOCOL.md §4.2: one code is full scale / 2^(bits-1) volts."""
    return adc_full_scale_v / 2.0 ** (adc_bits - 1)


def adc_codes(bridge_mv: float, preamp_gain: float, volts_per_code: float) -> float:
    """Steps 4 and 5: the bridge voltage times the gain, counted in ADC codes (not rounded)."""
    volts_at_adc = bridge_mv / 1000.0 * preamp_gain
    return volts_at_adc / volts_per_code


def flip_levels(signal: float, offset: float) -> tuple[float, float]:
    """Step 6, eq. (4)/(5) solved for the levels: (SET, RESET) = (offset + signal, offset - signal)."""
    return offset + signal, offset - signal


def coil_field_a_per_m(dac_code: int, dac_bits: int, dac_full_scale_ma: float, field_factor: float) -> float:
    """Step 7, eq. (9) and PROTOCOL.md §10: the field a DAC code puts along its sensor's +axis."""
    current_ma = dac_code / 2.0 ** (dac_bits - 1) * dac_full_scale_ma
    return current_ma * field_factor


def along(direction: Any, field: Any) -> float:
    """The component of a board-frame field along a sensor's unit direction (a dot product)."""
    return float(sum(float(d) * float(f) for d, f in zip(direction, field, strict=True)))


# --- attitude and tilt (PROTOCOL.md §10, AN00022 section 9) --------------------------------------

def specific_force_g(pitch_deg: float, roll_deg: float) -> tuple[float, float, float]:
    """PROTOCOL.md §10: at rest f = (+sin theta, -sin phi cos theta, -cos phi cos theta) g."""
    t, p = math.radians(pitch_deg), math.radians(roll_deg)
    return math.sin(t), -math.sin(p) * math.cos(t), -math.cos(p) * math.cos(t)


def board_frame(north_east_down: Any, heading_deg: float, pitch_deg: float, roll_deg: float) -> list[float]:
    """An earth-frame (north, east, down) vector seen in the board frame (x forward, y right, z down).

    The textbook direction-cosine matrix of yaw psi, then pitch theta, then roll phi, element by element;
    tests/test_oracle.py holds it to PROTOCOL.md §10 (level: Hx = H cos psi, Hy = -H sin psi; gravity:
    `specific_force_g`)."""
    cy, sy = math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))
    ct, st = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
    cr, sr = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    dcm = (
        (ct * cy, ct * sy, -st),
        (sr * st * cy - cr * sy, sr * st * sy + cr * cy, sr * ct),
        (cr * st * cy + sr * sy, cr * st * sy - sr * cy, cr * ct),
    )
    return [along(row, north_east_down) for row in dcm]


def tilt_error_eq14_deg(tilt_deg: float, inclination_deg: float) -> float:
    """Eq. (14): epsilon_max = arctan(tan delta * sin tau)."""
    return math.degrees(math.atan(math.tan(math.radians(inclination_deg)) * math.sin(math.radians(tilt_deg))))


# --- a board's true figures, and what the chain says it reads ------------------------------------

@dataclass(frozen=True)
class Board:
    """The figures of one board that the chain needs, per axis where they differ by axis."""

    supply_v: float
    adc_bits: int
    adc_full_scale_v: float
    preamp_gain: tuple[float, ...]
    sensitivity_mv_per_v_per_ka_per_m: tuple[float, ...]
    sensitivity_tempco_pct_per_k: tuple[float, ...] = (0.0, 0.0, 0.0)  # each axis its own
    offset_mv_per_v: tuple[float, ...] = (0.0, 0.0, 0.0)
    offset_drift_uv_per_v_per_k: tuple[float, ...] = (0.0, 0.0, 0.0)
    dac_bits: int = 16
    dac_full_scale_ma: float = 10.0
    coil_field_factor_a_per_m_per_ma: tuple[float, ...] = (0.0, 0.0, 0.0)
    sensor_directions: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    @classmethod
    def from_describe(cls, parameters: dict[str, Any]) -> Board:
        """From the "parameters" of `compass-bench mock --describe` (the control command `describe`)."""
        p = parameters
        return cls(
            supply_v=float(p["supply_v"]), adc_bits=int(p["adc_bits"]), adc_full_scale_v=float(p["adc_full_scale_v"]),
            preamp_gain=tuple(float(g) for g in p["preamp_gain"]),
            sensitivity_mv_per_v_per_ka_per_m=tuple(float(s) for s in p["sensitivity_mv_per_v_per_ka_per_m"]),
            sensitivity_tempco_pct_per_k=tuple(float(t) for t in p["sensitivity_tempco_pct_per_k"]),
            offset_mv_per_v=tuple(float(o) for o in p["offset_mv_per_v"]),
            offset_drift_uv_per_v_per_k=tuple(float(d) for d in p["offset_drift_uv_per_v_per_k"]),
            dac_bits=int(p["dac_bits"]), dac_full_scale_ma=float(p["dac_full_scale_ma"]),
            coil_field_factor_a_per_m_per_ma=tuple(float(k) for k in p["coil_field_factor_a_per_m_per_ma"]),
            sensor_directions=tuple(tuple(float(c) for c in d) for d in p["sensor_directions"]),
        )

    @classmethod
    def nominal(cls, info: Any) -> Board:
        """What the host may assume of any KMZ52 board: Table 1's typical sensitivity and the
        supply, gain and ADC the board reports in IDENTIFY (a drivers BoardInfo or its JSON dict)."""
        get = (lambda k: info[k]) if isinstance(info, dict) else (lambda k: getattr(info, k))
        gain = float(get("preamp_gain"))
        return cls(supply_v=float(get("sensor_supply_v")), adc_bits=int(get("adc_bits")),
                   adc_full_scale_v=float(get("adc_full_scale_v")), preamp_gain=(gain, gain, gain),
                   sensitivity_mv_per_v_per_ka_per_m=(TABLE1_SENSITIVITY_MV_PER_V_PER_KA_PER_M,) * 3)

    @property
    def volts_per_code(self) -> float:
        return adc_volts_per_code(self.adc_full_scale_v, self.adc_bits)

    def signal_codes(self, axis: int, field_a_per_m: float, temperature_c: float = REFERENCE_TEMPERATURE_C) -> float:
        """Offset-free flipped signal (eq. 4) of ``axis`` in a sensed field, in ADC codes."""
        s = sensitivity_at(self.sensitivity_mv_per_v_per_ka_per_m[axis], self.sensitivity_tempco_pct_per_k[axis],
                           temperature_c)
        return adc_codes(bridge_output_mv(s, self.supply_v, field_a_per_m), self.preamp_gain[axis],
                         self.volts_per_code)

    def offset_codes(self, axis: int, temperature_c: float = REFERENCE_TEMPERATURE_C) -> float:
        """Bridge offset (eq. 5) of ``axis`` in ADC codes."""
        o = offset_at_mv_per_v(self.offset_mv_per_v[axis], self.offset_drift_uv_per_v_per_k[axis], temperature_c)
        return adc_codes(bridge_offset_mv(o, self.supply_v), self.preamp_gain[axis], self.volts_per_code)

    def codes_per_a_per_m(self, axis: int, temperature_c: float = REFERENCE_TEMPERATURE_C) -> float:
        return self.signal_codes(axis, 1.0, temperature_c)

    def coil_field_a_per_m(self, axis: int, dac_code: int) -> float:
        return coil_field_a_per_m(dac_code, self.dac_bits, self.dac_full_scale_ma,
                                  self.coil_field_factor_a_per_m_per_ma[axis])

    def sensed_a_per_m(self, axis: int, board_field_a_per_m: Any) -> float:
        """The component of a board-frame field (e.g. a field override) along the sensor of ``axis``."""
        return along(self.sensor_directions[axis], board_field_a_per_m)


def host_field_a_per_m(true: Board, nominal: Board, axis: int, sensed_a_per_m: float,
                       temperature_c: float = REFERENCE_TEMPERATURE_C) -> float:
    """What an open-loop reading must show: the true board's codes read back with nominal figures."""
    return true.signal_codes(axis, sensed_a_per_m, temperature_c) / nominal.codes_per_a_per_m(axis)


def host_bridge_mv_per_v(nominal: Board, axis: int, codes: float) -> float:
    """ADC codes referred back to the bridge with nominal figures (steps 5, 4 and 2 backwards), mV/V."""
    volts_at_bridge = codes * nominal.volts_per_code / nominal.preamp_gain[axis]
    return volts_at_bridge * 1000.0 / nominal.supply_v


def host_offset_mv_per_v(true: Board, nominal: Board, axis: int,
                         temperature_c: float = REFERENCE_TEMPERATURE_C) -> float:
    """What a reading's offset must show in mV/V: the true offset codes read back with nominal figures."""
    return host_bridge_mv_per_v(nominal, axis, true.offset_codes(axis, temperature_c))


def host_sensitivity_mv_per_v_per_ka_per_m(true: Board, nominal: Board, axis: int) -> float:
    """The bridge sensitivity a host sees through the nominal gain: the true codes of 1 kA/m, referred back."""
    return host_bridge_mv_per_v(nominal, axis, true.signal_codes(axis, 1000.0))


# --- the simulator's public truth -----------------------------------------------------------------

def _control(sim: Any, line: str) -> dict[str, Any]:
    from mocks.control import execute  # the run-time control protocol of PROTOCOL.md §8, not the physics
    answer = execute(sim, line)
    assert answer.startswith("ok "), answer
    result: dict[str, Any] = json.loads(answer[3:])
    return result


def true_board(sim: Any) -> Board:
    """The chain figures of a simulated board, from its `describe` answer."""
    return Board.from_describe(_control(sim, "describe"))


def field_along_sensors(sim: Any) -> list[float]:
    """The external field along each sensor now (A/m), from the board's `truth` answer."""
    return [float(v) for v in _control(sim, "truth")["field_along_sensors_a_per_m"]]


def temperature_c(sim: Any) -> float:
    """The board's temperature now, from its `truth` answer."""
    return float(_control(sim, "truth")["temperature_c"])
