"""Signal conditioning on the simulated board, checked against its true parameters."""

from __future__ import annotations

import numpy as np
import pytest

from bench.algorithms.conditioning import (
    correct_nonorthogonality,
    correct_sensitivity,
    fit_rotation,
    flip_signal,
    sensitivity_ratio_from_rotation,
)
from bench.algorithms.direction import heading_deg
from bench.procedures.measure import FeedbackSaturated, OffsetRefresher, measure_feedback, read_field
from firmware_protocol.messages import Axis
from tests import oracle
from tests.conftest import open_sim


def _true_codes(sim, axis: int) -> tuple[float, float]:
    """(signal, offset) in ADC codes that AN00022's chain (tests/oracle.py) gives for the board's
    true figures, the field along its sensor and its temperature now (its `describe` and `truth`)."""
    board, t = oracle.true_board(sim), oracle.temperature_c(sim)
    sensed = oracle.field_along_sensors(sim)[axis]
    return board.signal_codes(axis, sensed, t), board.offset_codes(axis, t)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_flipping_gives_the_true_offset_free_field_and_no_flip_carries_the_offset(seed: int) -> None:
    board, sim = open_sim(f"mock://?profile=typical&seed={seed}&heading_deg=70")
    flipped = read_field(board, averaging=64)
    single = read_field(board, averaging=64, flip=False)
    for i in range(2):
        true_signal, true_offset = _true_codes(sim, i)
        # 3 sigma of 0.02 A/m noise over 64 conversions, at 128 codes per A/m (tests/test_oracle.py), + 1 code
        noise_codes = 3 * 0.02 / np.sqrt(64) * 128.0 + 1.0
        assert flipped.signal_code[i] == pytest.approx(true_signal, abs=noise_codes)
        assert flipped.offset_code[i] == pytest.approx(true_offset, abs=noise_codes)
        assert single.signal_code[i] == pytest.approx(true_signal + true_offset, abs=noise_codes)
        assert abs(true_offset) > 10 * noise_codes  # the offset is there to be cancelled


def test_offset_refresh_error_grows_with_the_refresh_interval() -> None:
    """Eq. 6 while the board warms by 0.5 K per sample: a stale Vo costs more the older it is."""
    errors = {}
    for every_n in (1, 5, 20, 60):
        board, sim = open_sim("mock://?profile=worst&noise_a_per_m=0&seed=2")
        sim.set_field_override((15.0, -9.0, 0.0))
        refresher = OffsetRefresher(board, every_n=every_n, averaging=4)
        diffs = []
        for k in range(120):
            sim.set_runtime("temperature_c", 10.0 + 0.5 * k)
            signal, _ = refresher.read()
            truth = _true_codes(sim, 0)[0]
            diffs.append(signal[0] - truth)
        errors[every_n] = float(np.sqrt(np.mean(np.square(diffs))))
        assert refresher.refreshes == -(-120 // every_n)
    assert errors[1] < 1.0  # refreshing every sample is plain flipping: quantisation only
    assert errors[1] < errors[5] < errors[20] < errors[60]
    drift = 3.0e-3 * 0.5 * 5.0 * 100 / 1000 / (2.048 / 32768)  # codes per sample at the drift limit
    sawtooth_rms = drift * np.sqrt((60 - 1) * (2 * 60 - 1) / 6)  # error j*drift, j = 0..59 after each refresh
    assert errors[60] == pytest.approx(sawtooth_rms, rel=0.05)


def test_refresh_by_time(clock) -> None:
    board, _ = open_sim("mock://?profile=ideal", clock=clock)
    refresher = OffsetRefresher(board, every_s=1.0, averaging=1)
    flags = []
    for _ in range(10):
        flags.append(refresher.read()[1])
        clock.sleep(0.3)
    assert flags == [True, False, False, False, True, False, False, False, True, False]


def _rotation(board, sim, headings, averaging=16):
    vx, vy = [], []
    for psi in headings:
        sim.set_runtime("heading_deg", float(psi))
        r = read_field(board, averaging=averaging)
        vx.append(r.signal_code[0])
        vy.append(r.signal_code[1])
    return np.array(vx), np.array(vy)


QUIET_IRON = "mock://?profile=typical&hard_iron_tol_pct=0&soft_iron_tol_pct=0"


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_sensitivity_difference_and_beta_from_a_rotation(seed: int) -> None:
    board, sim = open_sim(f"{QUIET_IRON}&seed={seed}")
    headings = np.arange(0, 360, 5.0)
    vx, vy = _rotation(board, sim, headings)
    p = sim.params
    truth = oracle.true_board(sim)
    true_ratio = truth.codes_per_a_per_m(0) / truth.codes_per_a_per_m(1)  # eq. 7: Vx,pp / Vy,pp
    assert sensitivity_ratio_from_rotation(vx, vy) == pytest.approx(true_ratio, rel=2e-3)  # eq. 7 by extremes
    known = fit_rotation(vx, vy, headings)
    assert known.sensitivity_ratio == pytest.approx(true_ratio, rel=5e-4)
    assert known.beta_deg == pytest.approx(p.beta_deg, abs=0.05)
    # corrected by eq. 7 and eq. 8 the heading error drops to the noise
    vy_c = correct_nonorthogonality(vx, correct_sensitivity(vy, known.sensitivity_ratio), known.beta_deg)
    raw_error = (heading_deg(vx, vy) - headings + 180) % 360 - 180
    fixed_error = (heading_deg(vx, vy_c) - headings + 180) % 360 - 180
    assert np.max(np.abs(fixed_error)) < 0.1 < np.max(np.abs(raw_error))


def test_eq8_in_this_sign_convention() -> None:
    psi = np.radians(np.arange(0, 360, 10.0))
    for beta in (-2.0, 1.0, 2.0):
        b = np.radians(beta)
        vx, vy = 5 * np.cos(psi), -5 * np.sin(psi - b)  # y axis rotated by beta towards +x
        assert correct_nonorthogonality(vx, vy, beta) == pytest.approx(-5 * np.sin(psi), abs=1e-12)


HORIZONTAL = 18.8


def _field_x(board, sim, temperature_c: float, scale: float = 1.0) -> tuple[float, float]:
    sim.set_runtime("temperature_c", temperature_c)
    sim.set_runtime("sensitivity_scale", scale)
    closed = measure_feedback(board, axes=[Axis.X], averaging=16)
    assert closed.converged
    open_loop = read_field(board, averaging=16, axes=[Axis.X]).field_a_per_m[0]
    return closed.field_a_per_m[0], open_loop


def test_feedback_reading_is_stable_over_temperature_open_loop_is_not() -> None:
    board, sim = open_sim("mock://?profile=typical&seed=6")
    sim.set_field_override((HORIZONTAL, 0.0, 0.0))
    temps = [0.0, 25.0, 50.0, 75.0, 100.0]
    closed, open_loop = zip(*(_field_x(board, sim, t) for t in temps))
    spread = lambda v: (max(v) - min(v)) / v[1]  # noqa: E731  (relative to the 25 degC reading)
    assert spread(closed) <= 0.012  # the coil's 0.01 %/K over 100 K, plus noise
    assert spread(open_loop) == pytest.approx(0.31, abs=0.01)  # the sensor's -0.31 %/K
    assert np.mean(closed) == pytest.approx(HORIZONTAL, rel=0.01)


def test_feedback_reading_ignores_the_sensor_sensitivity() -> None:
    board, sim = open_sim("mock://?profile=typical&seed=7")
    sim.set_field_override((HORIZONTAL, -4.0, 0.0))
    readings = [_field_x(board, sim, 25.0, scale)[0] for scale in (0.7, 1.0, 1.3)]
    assert (max(readings) - min(readings)) / readings[1] < 0.001


def test_field_beyond_the_coil_range_is_an_explicit_error() -> None:
    board, sim = open_sim("mock://?profile=ideal&dac_full_scale_ma=5")  # coil range +/-110 A/m
    sim.set_field_override((150.0, 0.0, 0.0))
    with pytest.raises(FeedbackSaturated, match="axis x.*mA"):
        measure_feedback(board, axes=[Axis.X])
    assert board.get_state().dac_codes[0] == 0  # the coil is released afterwards


def test_flip_signal_is_eq4_and_eq5() -> None:
    v, o = flip_signal([3.0, 10.0], [1.0, -4.0])
    assert list(v) == [1.0, 7.0] and list(o) == [2.0, 3.0]
