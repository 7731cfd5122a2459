"""The tests' oracle (tests/oracle.py) against numbers printed in AN00022 and worked by hand."""

from __future__ import annotations

import math

import pytest

from . import oracle


def test_bridge_output_is_the_notes_worked_example() -> None:
    # Section 5.1: 16 (mV/V)/(kA/m) at Vcc = 5 V is 80 mV/(kA/m); 15 A/m gives about 1.2 mV.
    assert oracle.bridge_output_mv(16.0, 5.0, 1000.0) == pytest.approx(80.0)
    assert oracle.bridge_output_mv(16.0, 5.0, 15.0) == pytest.approx(1.2)


def test_offset_is_the_notes_worked_example() -> None:
    # Section 5.1: +/-1.5 mV/V at 5 V is +/-7.5 mV; 3 uV/(V K) over 100 K at 5 V is 1.5 mV.
    assert oracle.bridge_offset_mv(1.5, 5.0) == pytest.approx(7.5)
    drifted = oracle.offset_at_mv_per_v(1.5, 3.0, 125.0)
    assert oracle.bridge_offset_mv(drifted - 1.5, 5.0) == pytest.approx(1.5)


def test_sensitivity_falls_by_0_31_percent_per_kelvin() -> None:
    # Section 5.5.7: 16 * (1 - 0.0031 * 50) = 13.52 at 75 degC.
    assert oracle.sensitivity_at(16.0, -0.31, 75.0) == pytest.approx(13.52)


def test_codes_per_a_per_m_of_the_default_and_the_ideal_board() -> None:
    # 1 A/m: 16 * 5 * 0.001 = 0.08 mV at the bridge, x100 = 8 mV at the ADC.
    # 16 bits over +/-2.048 V: 2.048 / 32768 = 62.5 uV a code, so 8 mV / 62.5 uV = 128 codes.
    # 24 bits: 2.048 / 2^23 = 244.140625 nV a code, so 8 mV / 244.140625 nV = 32768 codes.
    default = oracle.Board(supply_v=5.0, adc_bits=16, adc_full_scale_v=2.048, preamp_gain=(100.0,) * 3,
                           sensitivity_mv_per_v_per_ka_per_m=(16.0,) * 3)
    assert default.volts_per_code == 62.5e-6
    assert default.codes_per_a_per_m(0) == pytest.approx(128.0, rel=1e-12)
    ideal = oracle.Board(supply_v=5.0, adc_bits=24, adc_full_scale_v=2.048, preamp_gain=(100.0,) * 3,
                         sensitivity_mv_per_v_per_ka_per_m=(16.0,) * 3)
    assert ideal.codes_per_a_per_m(1) == pytest.approx(32768.0, rel=1e-12)
    # an offset of 1 mV/V: 5 mV at the bridge, 0.5 V at the ADC, 0.5 / 62.5e-6 = 8000 codes
    with_offset = oracle.Board(supply_v=5.0, adc_bits=16, adc_full_scale_v=2.048, preamp_gain=(100.0,) * 3,
                               sensitivity_mv_per_v_per_ka_per_m=(16.0,) * 3, offset_mv_per_v=(1.0, 0.0, 0.0))
    assert with_offset.offset_codes(0) == pytest.approx(8000.0, rel=1e-12)


def test_coil_field_of_half_the_dac_range() -> None:
    # 16384 of a 16-bit DAC over +/-10 mA is 5 mA; at 22 (A/m)/mA that is 110 A/m.
    assert oracle.coil_field_a_per_m(16384, 16, 10.0, 22.0) == pytest.approx(110.0)
    assert oracle.coil_field_a_per_m(-16384, 16, 10.0, 22.0) == pytest.approx(-110.0)


def test_flip_levels_invert_eq4_and_eq5() -> None:
    # signal 2, offset 3: SET = 5, RESET = 1; (5 - 1) / 2 = 2 and (5 + 1) / 2 = 3.
    assert oracle.flip_levels(2.0, 3.0) == (5.0, 1.0)


def test_host_reading_of_a_board_off_its_nominal_figures() -> None:
    # a bridge 5 % less sensitive and a gain 1 % high read 0.95 * 1.01 = 0.9595 of the field
    true = oracle.Board(supply_v=5.0, adc_bits=16, adc_full_scale_v=2.048, preamp_gain=(101.0,) * 3,
                        sensitivity_mv_per_v_per_ka_per_m=(15.2,) * 3, offset_mv_per_v=(1.0, 0.0, 0.0))
    nominal = oracle.Board.nominal({"sensor_supply_v": 5.0, "adc_bits": 16, "adc_full_scale_v": 2.048,
                                    "preamp_gain": 100.0})
    assert oracle.host_field_a_per_m(true, nominal, 0, 20.0) == pytest.approx(20.0 * 0.9595)
    assert oracle.host_offset_mv_per_v(true, nominal, 0) == pytest.approx(1.01)
    assert oracle.host_sensitivity_mv_per_v_per_ka_per_m(true, nominal, 0) == pytest.approx(15.2 * 1.01)


def test_board_frame_follows_protocol_section_10() -> None:
    # level, heading psi, horizontal field H and vertical Z: (H cos psi, -H sin psi, Z)
    for psi in (0.0, 30.0, 90.0, 200.0):
        x, y, z = oracle.board_frame((18.75, 0.0, 44.18), psi, 0.0, 0.0)
        assert (x, y, z) == pytest.approx((18.75 * math.cos(math.radians(psi)),
                                           -18.75 * math.sin(math.radians(psi)), 44.18), abs=1e-12)
    # at rest the accelerometer reads the upward specific force (0, 0, -1 g) turned into the board frame
    for pitch, roll in ((0.0, 0.0), (20.0, 0.0), (0.0, 30.0), (-35.0, 50.0)):
        assert oracle.board_frame((0.0, 0.0, -1.0), 123.0, pitch, roll) == \
            pytest.approx(list(oracle.specific_force_g(pitch, roll)), abs=1e-12)
    # nose up 90 deg: the nose points up, so gravity's upward force lies along +x
    assert oracle.specific_force_g(90.0, 0.0) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)
    # right side down 90 deg: up is to the board's left, -y
    assert oracle.specific_force_g(0.0, 90.0) == pytest.approx((0.0, -1.0, 0.0), abs=1e-12)


def test_eq14_by_hand() -> None:
    # tan 67 deg = 2.35585, sin 5 deg = 0.0871557: atan(0.205323) = 11.603 deg
    assert oracle.tilt_error_eq14_deg(5.0, 67.0) == pytest.approx(11.603, abs=5e-4)
    assert oracle.tilt_error_eq14_deg(90.0, 67.0) == pytest.approx(67.0)  # section 9: at 90 deg it is delta


def test_no_test_takes_its_expected_reading_from_the_simulator_or_the_host() -> None:
    """Issue 20: expected values come from this oracle or hand-computed literals. A test that needs the
    chain calls tests/oracle.py; these names rebuild it from the code under test (mocks/ or bench/)."""
    from pathlib import Path
    banned = ("codes_per_a_per_m_nominal", "characterisation_keys", "attitude_matrix", "SensorModel",
              "bridge_mv_per_v(", "adc_full_scale_v / 2 **", "tilt_error_eq14_deg(5")
    here = Path(__file__).parent
    found = []
    for path in sorted(here.rglob("*.py")):
        if path.name in ("oracle.py", "test_oracle.py"):
            continue
        text = path.read_text(encoding="utf-8")
        found += [f"{path.relative_to(here)}: {name}" for name in banned if name in text]
    assert found == [], "use tests/oracle.py for the expected value: " + "; ".join(found)
