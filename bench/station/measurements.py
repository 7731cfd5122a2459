"""Every measurement the station makes, declared once: its name (with its unit in it), its unit, the
station step that makes it and what an operator reads for it.

The station records them under these names (station.py), a limits file may limit only these
(limits.py), the OpenHTF phases declare them (integrations/openhtf_plug.py), the station page labels
them (web/station.py) and the reports look them up (reports/). tests/bench/test_measurements.py holds
that no other module spells a name out.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_protocol.messages import Axis


@dataclass(frozen=True)
class Measurement:
    """One judged figure of a station run."""

    name: str
    unit: str
    step: str  # the station step (station.STEPS) that makes it
    label: str  # what the station page calls it


TEMPERATURE = Measurement("temperature_c", "degC", "self-test", "board temperature")
FLIP_EFFECT = {Axis.X: Measurement("flip_effect_x_a_per_m", "A/m", "self-test", "x flip effect"),
               Axis.Y: Measurement("flip_effect_y_a_per_m", "A/m", "self-test", "y flip effect")}
ADC_USE = {Axis.X: Measurement("adc_use_x_pct", "%", "self-test", "x ADC range used"),
           Axis.Y: Measurement("adc_use_y_pct", "%", "self-test", "y ADC range used")}
COIL_RESPONSE = {Axis.X: Measurement("coil_response_x_ratio", "", "self-test", "x compensation coil response"),
                 Axis.Y: Measurement("coil_response_y_ratio", "", "self-test", "y compensation coil response")}
OFFSET = {Axis.X: Measurement("offset_x_mv_per_v", "mV/V", "offset", "x bridge offset"),
          Axis.Y: Measurement("offset_y_mv_per_v", "mV/V", "offset", "y bridge offset")}
FIELD_STRENGTH = Measurement("field_strength_a_per_m", "A/m", "fit", "field strength at the fixture")
HARD_IRON = Measurement("hard_iron_pct", "%", "fit", "hard iron")
SOFT_IRON_AXIS_RATIO = Measurement("soft_iron_axis_ratio", "", "fit", "soft-iron axis ratio")
FIT_RESIDUAL = Measurement("fit_residual_pct", "%", "fit", "fit residual")
VERIFY_MAX_ERROR = Measurement("verify_max_error_deg", "deg", "verify", "worst heading error")
VERIFY_RMS_ERROR = Measurement("verify_rms_error_deg", "deg", "verify", "RMS heading error")

# in the order the station makes them
ALL: tuple[Measurement, ...] = (
    TEMPERATURE, FLIP_EFFECT[Axis.X], ADC_USE[Axis.X], FLIP_EFFECT[Axis.Y], ADC_USE[Axis.Y],
    COIL_RESPONSE[Axis.X], COIL_RESPONSE[Axis.Y], OFFSET[Axis.X], OFFSET[Axis.Y],
    FIELD_STRENGTH, HARD_IRON, SOFT_IRON_AXIS_RATIO, FIT_RESIDUAL, VERIFY_MAX_ERROR, VERIFY_RMS_ERROR,
)
NAMES: tuple[str, ...] = tuple(m.name for m in ALL)
BY_NAME: dict[str, Measurement] = {m.name: m for m in ALL}


def of_step(step: str) -> tuple[Measurement, ...]:
    """The measurements ``step`` makes, in the order it makes them."""
    return tuple(m for m in ALL if m.step == step)
