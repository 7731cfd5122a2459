"""The chamber run (bench.station.chamber): each compensation coil's own tempco from a board held still while a
climatic chamber steps from -40 to +85 degC, against the simulator's true coil tempcos; chamber specs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bench.procedures.measure import coil_tempco_fits
from bench.station.chamber import (
    Chamber,
    ChamberError,
    ChamberRunRefused,
    ChamberSpecError,
    ControlChamber,
    SimulationChamber,
    chamber_run,
    open_chamber,
)
from bench.station.stages import open_stage
from drivers import ManualClock, open_board
from firmware_protocol.messages import Axis
from tests.bench.cli.test_cli import mock_process
from tests.conftest import open_sim


@pytest.mark.parametrize("seed", [4, 28])
def test_a_chamber_run_measures_each_coils_tempco_of_a_worst_tilted_board(seed: int) -> None:
    board, sim = open_sim(f"mock://?profile=worst&seed={seed}&axes=xyz&accelerometer=1")
    chamber = SimulationChamber(sim, board.clock)  # a real chamber's 10 minutes' soak per step, simulated
    assert isinstance(chamber, Chamber)
    seen: list[tuple[int, int, str]] = []
    result = chamber_run(board, chamber, open_stage("mock", board), progress=lambda d, t, n: seen.append((d, t, n)))
    true = sim.params.coil_tempco_pct_per_k
    assert [c.axis for c in result.coils] == [Axis.X, Axis.Y, Axis.Z]
    for i, coil in enumerate(result.coils):
        assert abs(true[i] - 0.01) > 9e-4  # the premise: `worst` coils sit at the tolerance, 0.001 %/K off 0.01
        assert coil.reason == "" and coil.tempco_pct_per_k == pytest.approx(true[i], abs=2e-4), (i, coil, true[i])
        assert coil.heading_deg in (45.0, 225.0) and coil.field_a_per_m >= 5.0
    # the board's own sensor, not the setpoints: it spans the chamber's range as the simulator's truth has it
    assert min(result.board_temperature_c) == pytest.approx(-40.0, abs=0.5)
    assert max(result.board_temperature_c) == pytest.approx(85.0, abs=0.5)
    assert result.readings == 2 * 6 * 3 and result.readings_flagged == 0
    assert sim.env.temperature_c == 25.0 and not any(board.get_state().dac_codes)  # left at 25 degC, coils off
    assert seen[0][:2] == (0, 12) and seen[-1][:2] == (12, 12) and "degC" in seen[0][2]
    assert result.seconds >= 13 * 600.0  # every step soaked, on the simulated clock
    assert set(result.measured()) == {Axis.X, Axis.Y, Axis.Z}
    assert result.as_dict()["coil_tempco_pct_per_k"] == [c.tempco_pct_per_k for c in result.coils]


def _heading_where_x_sees_no_field(sim) -> float:
    best = min(np.arange(0.0, 360.0, 0.5), key=lambda psi: abs(_field_x_at(sim, psi)))
    sim.set_runtime("heading_deg", 0.0)
    return float(best)


def _field_x_at(sim, psi: float) -> float:
    sim.set_runtime("heading_deg", float(psi))
    return float(sim.true_field_at_sensors()[0])


def test_without_a_stage_an_axis_the_field_misses_is_reported_not_guessed() -> None:
    """Board as it stands, at a heading where the field along x is nearly nothing: x comes back None with
    the reason; y (which then sees the whole horizontal field) is measured."""
    board, sim = open_sim("mock://?profile=worst&seed=4")
    psi = _heading_where_x_sees_no_field(sim)
    sim.set_runtime("heading_deg", psi)
    assert abs(sim.true_field_at_sensors()[0]) < 1.0  # the premise
    chamber = open_chamber("mock", board)  # the command line's: no soak, the host told the temperature moved
    assert isinstance(chamber, SimulationChamber)
    result = chamber_run(board, chamber)
    x, y = result.coils
    assert x.tempco_pct_per_k is None and "too little field" in x.reason
    assert y.tempco_pct_per_k == pytest.approx(sim.params.coil_tempco_pct_per_k[1], abs=2e-4)
    assert result.headings_deg == (None,) and result.measured() == {Axis.Y: y.tempco_pct_per_k}


def test_a_span_too_small_is_reported_for_every_axis() -> None:
    board, sim = open_sim("mock://?profile=typical&seed=2")
    result = chamber_run(board, SimulationChamber(sim, board.clock), open_stage("mock", board),
                         steps_c=(20.0, 25.0, 30.0))
    assert all(c.tempco_pct_per_k is None and "span is too small" in c.reason for c in result.coils)
    assert result.measured() == {} and result.temperature_span_k == pytest.approx(10.0, abs=0.1)


@pytest.mark.parametrize(("url", "coils", "says"), [
    ("mock://?profile=typical&temperature_sensor=false", True, "temperature sensor"),
    ("mock://?profile=typical", False, "no compensation coils"),
])
def test_a_board_the_run_cannot_measure_is_refused_with_the_cause(url: str, coils: bool, says: str) -> None:
    board, sim = open_sim(url)
    if not coils:  # a board whose IDENTIFY reports no coil (factor 0, PROTOCOL.md §4.2); the simulator always has them
        board._info = dataclasses.replace(board.info, coil_field_factor_a_per_m_per_ma=(0.0, 0.0))
    with pytest.raises(ChamberRunRefused) as info:
        chamber_run(board, SimulationChamber(sim, board.clock))
    assert says in str(info.value) and info.value.exit_code == 2
    assert sim.env.temperature_c == 25.0  # refused before the chamber moved


def test_coil_tempco_fits_say_why_not() -> None:
    t = np.array([-40.0, 0.0, 40.0, 85.0])
    field = np.column_stack([20.0 * (1 + 0.002 / 100 * (t - 25.0)), np.full(4, 1.0)])
    (x, x_why, x_field), (y, y_why, _) = coil_tempco_fits(t, field)
    assert x == pytest.approx(0.008, abs=1e-9) and x_why == "" and x_field == pytest.approx(20.0, abs=0.01)
    assert y is None and "too little field" in y_why
    assert all(c is None and "3 or more" in why for c, why, _ in coil_tempco_fits([], [], n_axes=2))


def test_a_simulator_process_is_set_through_its_control_endpoint() -> None:
    with mock_process("--pty", "mock://?profile=typical&seed=3") as (port, control):
        host, _, number = control.split(" ", 1)[1].rpartition(":")
        clock = ManualClock()
        chamber = open_chamber(f"mock-control:{host}:{number}", clock=clock)
        assert isinstance(chamber, ControlChamber)
        chamber.set_temperature_c(-40.0)
        chamber.wait_settled()
        assert chamber.temperature_c() == -40.0
        board = open_board(port, timeout_s=2.0)
        try:
            assert board.read_temperature_c() == pytest.approx(-40.0, abs=0.5)  # the board's own sensor sees it
        finally:
            board.close()
        with pytest.raises(ChamberError, match="must be within"):
            chamber.set_temperature_c(400.0)


def test_a_chamber_that_does_not_answer_is_an_error_not_a_hang() -> None:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    chamber = open_chamber(f"mock-control:127.0.0.1:{free}", clock=ManualClock())
    with pytest.raises(ChamberError, match="chamber 127.0.0.1:"):
        chamber.set_temperature_c(20.0)


@pytest.mark.parametrize(("spec", "says"), [
    ("oven:3", "unknown chamber; expected one of mock, mock-control:..."),
    ("mock-control:nohost", "expected mock-control:HOST:PORT"),
    ("mock-control:127.0.0.1:99999", "expected mock-control:HOST:PORT"),
    ("mock:x", "takes nothing after it"),
    ("mock", "use it with --port mock://"),
])
def test_bad_chamber_specs_are_named(spec: str, says: str) -> None:
    with pytest.raises(ChamberSpecError) as info:
        open_chamber(spec)
    assert says in str(info.value) and info.value.exit_code == 2


class _InterruptedAt:
    """A chamber whose operator presses Ctrl-C as it is set to ``at_c`` (the run is then mid-way, coils on)."""

    def __init__(self, inner: SimulationChamber, at_c: float) -> None:
        self.inner, self.at_c, self.name = inner, at_c, inner.name

    def set_temperature_c(self, temperature_c: float) -> None:
        if temperature_c == self.at_c:
            raise KeyboardInterrupt
        self.inner.set_temperature_c(temperature_c)

    def wait_settled(self) -> None:
        self.inner.wait_settled()


def test_ctrl_c_mid_run_leaves_the_chamber_at_25_degc_and_the_coils_off() -> None:
    """Interrupted after -40 and -15 degC (the coils then nulling the field): the simulator's own temperature
    is back at 25 degC, not left at -15, and no coil current is left on (the board's own DAC codes)."""
    board, sim = open_sim("mock://?profile=worst&seed=4")
    chamber = _InterruptedAt(SimulationChamber(sim, board.clock), at_c=10.0)
    with pytest.raises(KeyboardInterrupt):
        chamber_run(board, chamber, open_stage("mock", board))  # type: ignore[arg-type]
    assert sim.env.temperature_c == 25.0 and not any(board.get_state().dac_codes)
