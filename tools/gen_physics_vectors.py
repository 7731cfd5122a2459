"""Regenerate vectors/physics.json: the KMZ52 physics cases that pin kmz_simavr's C model to mocks/physics.py.

    python -m tools.gen_physics_vectors [--check]

Each case: a board's true parameters, its environment, the magnetisation and coil currents, an axis, and
what mocks/physics.py's SensorModel gives for it (noise off): the pre-amplifier's output in volts and the
code of a 24-bit ADC at +/-2.048 V (the ATmega328P board's ADS1220). The C physics of the simavr runner
(ports/atmega328p/sim/physics.c, run by kmz_physics_check) must give the same; a test holds it to them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

VECTORS = Path(__file__).resolve().parent.parent / "firmware_protocol" / "vectors" / "physics.json"
ADC_BITS, ADC_FULL_SCALE_V = 24, 2.048
# the truth keys the C model takes (physics.h), and the environment's
TRUTH_KEYS = ("supply_v", "offset_mv_per_v", "offset_drift_uv_per_v_per_k", "sensitivity_mv_per_v_per_ka_per_m",
              "sensitivity_tempco_pct_per_k", "preamp_gain", "coil_field_factor_a_per_m_per_ma",
              "coil_tempco_pct_per_k", "sensor_directions", "soft_iron", "hard_iron_a_per_m", "linear_range_a_per_m",
              "saturation_a_per_m")


def _boards() -> list:
    from mocks.config import build_config
    from mocks.physics import draw_parameters
    typical = draw_parameters(build_config({"seed": 7, "axes": "xyz", "adc_bits": ADC_BITS, "noise_a_per_m": 0.0}))
    worst = draw_parameters(build_config({"seed": 11, "profile": "worst", "axes": "xyz", "adc_bits": ADC_BITS,
                                          "noise_a_per_m": 0.0}))
    return [typical, worst, dataclasses.replace(typical, linear_range_a_per_m=40.0, saturation_a_per_m=60.0)]


def _environments() -> list[dict[str, float]]:
    return [dict(heading_deg=0.0, pitch_deg=0.0, roll_deg=0.0, temperature_c=25.0, magnet_a_per_m=0.0,
                 earth_field_a_per_m=48.0, inclination_deg=67.0, sensitivity_scale=1.0),
            dict(heading_deg=137.0, pitch_deg=12.0, roll_deg=-8.0, temperature_c=-20.0, magnet_a_per_m=15.0,
                 earth_field_a_per_m=52.0, inclination_deg=60.0, sensitivity_scale=0.97),
            dict(heading_deg=291.5, pitch_deg=-30.0, roll_deg=25.0, temperature_c=70.0, magnet_a_per_m=0.0,
                 earth_field_a_per_m=35.0, inclination_deg=-40.0, sensitivity_scale=1.0)]


def cases() -> list[dict]:
    from mocks.physics import Environment, SensorModel
    out = []
    for b, params in enumerate(_boards()):
        for e, env_keys in enumerate(_environments()):
            for magnetisation, dac in ((1, (0, 0, 0)), (-1, (1200, -3100, 500)), (1, (-32768, 32767, 0))):
                env = Environment(declination_deg=0.0, **env_keys)  # type: ignore[arg-type]  # all floats
                model = SensorModel(params, env, np.random.default_rng(0))
                model.magnetisation[:] = magnetisation
                model.dac_codes = list(dac)
                for axis in range(3):
                    sensed = model.sensed_field(axis)
                    volts = float(model.bridge_mv_per_v(axis, np.array([sensed]))[0]) * params.supply_v / 1000.0 \
                        * params.preamp_gain[axis]
                    lsb = ADC_FULL_SCALE_V / float(1 << (ADC_BITS - 1))
                    code = int(np.clip(np.rint(volts / lsb), -(1 << (ADC_BITS - 1)), (1 << (ADC_BITS - 1)) - 1))
                    truth = {k: np.asarray(getattr(params, k), dtype=float).ravel().tolist() for k in TRUTH_KEYS}
                    out.append({"name": f"board{b}-env{e}-m{magnetisation:+d}-dac{dac[0]}-axis{axis}",
                                "truth": truth, "environment": env_keys, "magnetisation": magnetisation,
                                "coil_current_ma": [model.coil_current_ma(i) for i in range(3)], "axis": axis,
                                "preamp_v": volts, "adc_code": code})
    return out


def checker_line(case: dict) -> str:
    """One case as kmz_physics_check reads it: `KEY V...; ...; axis A`."""
    clauses = [f"{k} " + " ".join(repr(float(v)) for v in vs) for k, vs in case["truth"].items()]
    clauses += [f"{k} {float(v)!r}" for k, v in case["environment"].items()]
    clauses.append("magnetisation " + " ".join([str(case["magnetisation"])] * 3))
    clauses.append("coil_current_ma " + " ".join(repr(float(v)) for v in case["coil_current_ma"]))
    clauses.append(f"axis {case['axis']}")
    return "; ".join(clauses)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check that the committed vectors are current")
    args = parser.parse_args(argv)
    text = json.dumps(cases(), indent=1) + "\n"
    if args.check:
        current = VECTORS.exists() and json.loads(VECTORS.read_text()) == json.loads(text)
        if not current:
            print(f"{VECTORS} is not what mocks/physics.py gives: run python -m tools.gen_physics_vectors",
                  file=sys.stderr)
        return 0 if current else 1
    VECTORS.write_text(text)
    print(f"{VECTORS}: {len(json.loads(text))} cases")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
