"""The simulated board's physics, held against its own true parameters through the real driver."""

from __future__ import annotations

import numpy as np
import pytest

from bench.algorithms.conditioning import flip_signal
from drivers import DeviceError
from firmware_protocol import messages as m
from firmware_protocol.framing import HeaderFlag
from mocks.config import MockConfigError, parse_mock_url
from mocks.physics import draw_parameters
from tests import oracle
from tests.conftest import open_sim

QUIET = "mock://?profile=typical&noise_a_per_m=0&hysteresis_a_per_m=0&seed=5"


# The ideal profile's chain, by hand (tests/test_oracle.py): 1 A/m is 16 * 5 V * 0.001 = 0.08 mV at the
# bridge, 8 mV after the gain of 100; 24 bits over +/-2.048 V make a code 244.140625 nV: 32768 codes.
IDEAL_CODES_PER_A_PER_M = 32768.0


def test_flipped_signal_is_proportional_to_the_field(link) -> None:
    board, sim = open_sim(QUIET, link=link)
    truth = oracle.true_board(sim)
    for axis in (0, 1):
        fields = np.array([-60.0, -20.0, 0.0, 15.0, 45.0])
        got, expected = [], []
        for h in fields:
            vector = [0.0, 0.0, 0.0]
            vector[axis] = h
            sim.set_field_override(tuple(vector))
            reading = board.read_flipped(averaging=8)
            signal, _ = flip_signal(reading.set_code, reading.reset_code)
            got.append(signal[axis])
            expected.append(truth.signal_codes(axis, truth.sensed_a_per_m(axis, vector)))
        assert np.max(np.abs(np.array(got) - np.array(expected))) <= 0.5 + 1e-9  # half an LSB of quantisation


def test_flipped_mean_is_the_bridge_offset(link) -> None:
    board, sim = open_sim(QUIET, link=link)
    reading = board.read_flipped(averaging=8)
    _, offset = flip_signal(reading.set_code, reading.reset_code)
    truth = oracle.true_board(sim)
    for axis in (0, 1):
        assert offset[axis] == pytest.approx(truth.offset_codes(axis), abs=0.5)
        assert abs(truth.offset_mv_per_v[axis]) <= 1.5  # Table 1


def test_flipped_mean_drifts_with_temperature_by_the_true_drift(link) -> None:
    board, sim = open_sim("mock://?profile=worst&noise_a_per_m=0&hysteresis_a_per_m=0&seed=5", link=link)
    truth = oracle.true_board(sim)
    sim.set_runtime("temperature_c", 75.0)
    reading = board.read_flipped(averaging=8)
    _, offset = flip_signal(reading.set_code, reading.reset_code)
    for axis in (0, 1):
        # the worst profile's drift is +/-3 uV/(V K): over 50 K 0.15 mV/V, 0.75 mV at 5 V, 75 mV after the
        # gain of 100 (+/-1 %), about 1200 codes of 62.5 uV
        moved = truth.offset_codes(axis, 75.0) - truth.offset_codes(axis)
        assert abs(moved) > 1000
        assert offset[axis] == pytest.approx(truth.offset_codes(axis, 75.0), abs=0.5)


def test_sensitivity_falls_by_0_31_percent_per_kelvin(link) -> None:
    board, sim = open_sim(QUIET.replace("profile=typical", "profile=ideal"), link=link)
    sim.set_field_override((30.0, 0.0, 0.0))
    signal = {}
    for t in (0.0, 25.0, 75.0):
        sim.set_runtime("temperature_c", t)
        r = board.read_flipped(averaging=4)
        signal[t] = flip_signal(r.set_code, r.reset_code)[0][0]
    assert signal[75.0] / signal[25.0] == pytest.approx(1 - 0.0031 * 50, rel=1e-5)
    assert signal[0.0] / signal[25.0] == pytest.approx(1 + 0.0031 * 25, rel=1e-5)
    assert board.read_temperature_c() == 75.0


@pytest.mark.parametrize("profile", ["typical", "worst"])
def test_each_axis_and_coil_draws_its_own_temperature_coefficient(profile: str) -> None:
    sens, coil = [], []
    for seed in range(1, 41):
        p = draw_parameters(parse_mock_url(f"mock://?profile={profile}&seed={seed}&axes=xyz")[1])
        sens.append(p.sensitivity_tempco_pct_per_k)
        coil.append(p.coil_tempco_pct_per_k)
    sens_a, coil_a = np.array(sens), np.array(coil)
    assert np.all(np.abs(sens_a + 0.31) <= 0.05 + 1e-12) and np.all(np.abs(coil_a - 0.01) <= 0.001 + 1e-12)
    if profile == "worst":  # at the limit, either side
        assert np.allclose(np.abs(sens_a + 0.31), 0.05) and np.allclose(np.abs(coil_a - 0.01), 0.001)
    else:
        assert np.std(sens_a) > 0.02 and np.std(coil_a) > 0.0004  # spread over the whole tolerance
    assert np.mean(np.abs(sens_a[:, 0] - sens_a[:, 1])) > 0.02  # the axes differ: dS drifts with temperature
    ideal = draw_parameters(parse_mock_url("mock://?profile=ideal&seed=3")[1])
    assert ideal.sensitivity_tempco_pct_per_k == (-0.31,) * 3 and ideal.coil_tempco_pct_per_k == (0.01,) * 3


def test_the_drawn_tempco_is_what_the_board_does_and_a_nominal_correction_misses_it() -> None:
    board, sim = open_sim("mock://?profile=typical&seed=7&noise_a_per_m=0&hysteresis_a_per_m=0")
    p = sim.params
    sim.set_field_override((30.0, 30.0, 0.0))
    signal = {}
    for t in (25.0, 85.0):
        sim.set_runtime("temperature_c", t)
        r = board.read_flipped(averaging=4)
        signal[t] = flip_signal(r.set_code, r.reset_code)[0]
    misses = []
    for axis in (0, 1):
        ratio = signal[85.0][axis] / signal[25.0][axis]
        assert ratio == pytest.approx(1 + p.sensitivity_tempco_pct_per_k[axis] / 100 * 60, rel=5e-4)  # 1/2 LSB
        misses.append(ratio / (1 - 0.0031 * 60) - 1)  # what a host correcting with the nominal figure is left with
    assert max(abs(x) for x in misses) > 0.005  # 0.5 % of scale at 85 degC: degrees of heading with hard iron
    assert abs(misses[0] - misses[1]) > 0.002  # and a dS that the 25 degC calibration did not see


def test_the_coil_field_factor_follows_its_drawn_tempco() -> None:
    board, sim = open_sim("mock://?profile=typical&seed=9&noise_a_per_m=0&hysteresis_a_per_m=0")
    for t in (-40.0, 85.0):
        sim.set_runtime("temperature_c", t)
        for axis in (0, 1):
            k = sim.sensor.coil_field_factor(axis)
            assert k == pytest.approx(22.0 * (1 + sim.params.coil_tempco_pct_per_k[axis] / 100 * (t - 25)), rel=1e-12)


def test_compensation_current_shifts_the_field_by_factor_times_current(link) -> None:
    board, sim = open_sim(QUIET, link=link)
    sim.set_field_override((10.0, -5.0, 0.0))
    info = board.info
    base = flip_signal(*_pair(board))[0]
    code = info.ma_to_dac_code(0.5)  # 0.5 mA through the x coil
    board.set_compensation(m.Axis.X, code)
    shifted = flip_signal(*_pair(board))[0]
    truth = oracle.true_board(sim)
    expected_shift = truth.signal_codes(0, truth.coil_field_a_per_m(0, code))  # eq. 9, then the chain
    assert expected_shift > 100  # 0.5 mA is 11 A/m: well above quantisation
    assert shifted[0] - base[0] == pytest.approx(expected_shift, abs=1.0)
    assert shifted[1] == pytest.approx(base[1], abs=0.5)  # the y coil carries nothing
    assert board.get_state().dac_codes[0] == code


def _pair(board):
    r = board.read_flipped(averaging=4)
    return r.set_code, r.reset_code


def test_adc_clips_at_full_scale_and_says_so(link) -> None:
    board, sim = open_sim(QUIET + "&magnet_a_per_m=2000&upset_field_a_per_m=100000", link=link)
    reading = board.read_raw(averaging=4)
    top = 2 ** (sim.params.adc_bits - 1) - 1
    assert set(reading.clipped) == {m.Axis.X, m.Axis.Y}
    assert max(abs(c) for c in reading.level_code) in (top, top + 1)


def test_reset_flag_and_boot_counter_after_reset(link) -> None:
    board, sim = open_sim(QUIET, link=link)
    transport = board.transport
    boot = board.info.boot_counter
    transport.request(m.Ping(), idempotent=True)
    assert not transport.last_flags & HeaderFlag.RESET  # identify cleared it
    transport.request(m.Reset(), idempotent=False)
    transport.request(m.Ping(), idempotent=True)
    assert transport.last_flags & HeaderFlag.RESET
    info = board.identify()
    assert info.boot_counter == boot + 1
    transport.request(m.Ping(), idempotent=True)
    assert not transport.last_flags & HeaderFlag.RESET


def test_flip_reverses_the_signal_not_the_offset(link) -> None:
    board, sim = open_sim(QUIET, link=link)
    sim.set_field_override((20.0, 0.0, 0.0))
    board.flip(m.Polarity.SET)
    up = board.read_raw(averaging=4).level_code[0]
    board.flip(m.Polarity.RESET)
    down = board.read_raw(averaging=4).level_code[0]
    truth = oracle.true_board(sim)
    expected_up, expected_down = oracle.flip_levels(truth.signal_codes(0, truth.sensed_a_per_m(0, (20.0, 0.0, 0.0))),
                                                    truth.offset_codes(0))
    assert up == pytest.approx(expected_up, abs=1.0)
    assert down == pytest.approx(expected_down, abs=1.0)


def test_strong_field_flips_the_sensor_and_leaves_hysteresis_until_the_next_flip(link) -> None:
    board, sim = open_sim("mock://?profile=ideal&hysteresis_a_per_m=0.5", link=link)
    sim.set_field_override((5.0, 0.0, 0.0))
    before = flip_signal(*_pair(board))[0][0]
    board.flip(m.Polarity.SET)
    sim.set_field_override((5.0, -1500.0, 0.0))  # along the x sensor's easy axis, against it
    board.read_raw()
    assert sim.sensor.magnetisation[0] == -1  # flipped unprompted
    sim.set_field_override((250.0, 0.0, 0.0))  # beyond the linear range: leaves a residue
    board.read_raw()
    sim.set_field_override((5.0, 0.0, 0.0))
    board.flip(m.Polarity.SET)
    after = flip_signal(*_pair(board))[0][0]
    assert after == pytest.approx(before, abs=1.0)  # the next flips restore the sensor


def test_noise_matches_its_rms(link) -> None:
    board, sim = open_sim("mock://?profile=ideal&noise_a_per_m=0.5", link=link)
    sim.set_field_override((10.0, 10.0, 0.0))
    values = [board.read_raw(averaging=1).level_code[0] for _ in range(400)]
    rms_a_per_m = np.std(values) / IDEAL_CODES_PER_A_PER_M
    assert rms_a_per_m == pytest.approx(0.5, rel=0.15)


def test_level_board_reads_h_cos_psi_minus_h_sin_psi(link) -> None:
    board, sim = open_sim("mock://?profile=ideal&heading_deg=30", link=link)
    h = 48.0 * np.cos(np.radians(67.0))
    r = board.read_flipped(averaging=1)
    signal = flip_signal(r.set_code, r.reset_code)[0] / IDEAL_CODES_PER_A_PER_M
    assert signal[0] == pytest.approx(h * np.cos(np.radians(30)), abs=1e-3)
    assert signal[1] == pytest.approx(-h * np.sin(np.radians(30)), abs=1e-3)


def test_accelerometer_reads_minus_one_g_level_and_follows_pitch(link) -> None:
    board, sim = open_sim("mock://?profile=ideal&accelerometer=1&axes=xyz&pitch_deg=20&roll_deg=0", link=link)
    a = board.read_accel()
    assert a.x_g == pytest.approx(np.sin(np.radians(20)), abs=1e-5)
    assert a.z_g == pytest.approx(-np.cos(np.radians(20)), abs=1e-5)
    sim.set_runtime("pitch_deg", 0.0)
    sim.set_runtime("roll_deg", 30.0)
    a = board.read_accel()
    assert a.y_g == pytest.approx(-np.sin(np.radians(30)), abs=1e-5)  # right side down


def test_unfitted_parts_are_refused_by_the_board(link) -> None:
    board, sim = open_sim("mock://?profile=ideal", link=link)
    with pytest.raises(DeviceError):
        board.transport.request(m.ReadRaw(0x04, 1), idempotent=True)
    with pytest.raises(DeviceError):
        board.transport.request(m.SetCompensation(2, 5), idempotent=True)


def test_dead_flip_coil_leaves_no_flip_effect(link) -> None:
    board, sim = open_sim("mock://?profile=ideal&flip_coil=dead&heading_deg=45", link=link)
    r = board.read_flipped(averaging=1)
    signal, _ = flip_signal(r.set_code, r.reset_code)
    assert np.all(np.abs(signal) < 1.0)


def test_same_seed_same_board_other_seed_other_board() -> None:
    a = draw_parameters(parse_mock_url("mock://?seed=11")[1])
    b = draw_parameters(parse_mock_url("mock://?seed=11")[1])
    c = draw_parameters(parse_mock_url("mock://?seed=12")[1])
    assert a == b and a != c


def test_worst_profile_puts_each_tolerance_at_its_limit() -> None:
    p = draw_parameters(parse_mock_url("mock://?profile=worst&seed=4")[1])
    assert abs(p.beta_deg) == 2.0 and abs(p.delta_s_pct) == 5.0
    assert all(abs(o) == 1.5 for o in p.offset_mv_per_v)
    h = 48.0 * np.cos(np.radians(67.0))
    assert np.linalg.norm(p.hard_iron_a_per_m) == pytest.approx(0.5 * h)


@pytest.mark.parametrize("url, fragment", [
    ("mock://?bogus=1", "unknown key 'bogus'"),
    ("mock://?noise_a_per_m=lots", "is not a number"),
    ("mock://?adc_bits=40", "out of range"),
    ("mock://?axes=xz", "xy or xyz"),
    ("mock://?seed=1&seed=2", "given twice"),
    ("mock://?profile=missing", "neither a built-in"),
    ("mock://path", "no path") ,
])
def test_bad_configuration_is_named(url: str, fragment: str) -> None:
    with pytest.raises(MockConfigError, match=fragment):
        parse_mock_url(url)


def test_profile_file_overlays_a_builtin(tmp_path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text('profile = "ideal"\nnoise_a_per_m = 0.1\n')
    config = parse_mock_url(f"mock://?profile={path}")[1]
    assert config["noise_a_per_m"] == 0.1 and config["adc_bits"] == 24
    path.write_text("noise_a_per_m = [1, 2]\n")
    with pytest.raises(MockConfigError, match="noise_a_per_m"):
        parse_mock_url(f"mock://?profile={path}")
    path.write_text("noise_a_per_m = \n")
    with pytest.raises(MockConfigError, match="not valid TOML"):
        parse_mock_url(f"mock://?profile={path}")


def test_nvm_file_keeps_calibration_and_boot_counter(tmp_path, link) -> None:
    url = f"mock://?profile=ideal&nvm_file={tmp_path / 'board.nvm'}"
    board, _ = open_sim(url, link=link)
    board.cal_write(b"\x01\x02\x00\x03", record_format=7)
    first_boot = board.info.boot_counter
    board.close()
    again, _ = open_sim(url, link=link)
    assert again.cal_read() == (7, b"\x01\x02\x00\x03")
    assert again.info.boot_counter == first_boot + 1



@pytest.mark.parametrize("url", ["mock://?profile=typical&seed=3", "mock://?profile=worst&seed=5&axes=xyz",
                                 "mock://?profile=typical&seed=9&noise_a_per_m=0&temperature_c=70"])
def test_a_single_conversion_is_the_averaging_path_to_the_bit(url: str) -> None:
    """A stream sample (one conversion) takes a float path (the sensor model's _one_code); it gives the code
    numpy's array path gives for the same field and noise draw: linear, saturating, clipping, hot, with coil
    currents."""
    from mocks import simulation_for_url
    sim, twin = simulation_for_url(url), simulation_for_url(url)
    model = twin.sensor

    def array_path(axis: int, h: float, lsb: float) -> int:  # convert()'s own path for count > 1, on one element
        return int(np.clip(model.codes(axis, h, 1, lsb), -(1 << 62), 1 << 62).astype(np.int64)[0])

    model._one_code = array_path  # type: ignore[method-assign]
    rng = np.random.default_rng(1)
    axes = tuple(range(len(sim.params.axes)))
    for k in range(300):
        field = float(rng.choice([rng.normal(0.0, 60.0), rng.uniform(-3000.0, 3000.0)]))  # linear to far beyond
        for board in (sim, twin):
            board.sensor.env.field_override_a_per_m = (field, -0.5 * field, 0.25 * field)
            board.sensor.dac_codes = [k * 37 % 4000 - 2000, -k * 11 % 3000, 0]
        assert sim.sensor.convert(axes, 1) == model.convert(axes, 1), (k, field)
