"""Board state owned in one place: every way of learning of a reset re-applies it, and a new
connection is never answered from an earlier one's reply cache (issue 16)."""

from __future__ import annotations

import pytest

from benchmarks.soak import soak
from drivers import open_board
from firmware_protocol.messages import Axis, Polarity
from tests.bench.cli.test_cli import _control, mock_process
from tests.conftest import open_sim

URL = "mock://?profile=ideal&seed=5&heading_deg=40"


@pytest.mark.parametrize("link", ["serial", "i2c"])
def test_a_reset_seen_only_by_identify_is_not_swallowed(link: str) -> None:
    """The board reboots; the host's next request is identify(), which clears the RESET flag. The
    boot counter changed, so the polarity and the currents are put back before a reading returns."""
    board, sim = open_sim(URL, link=link)
    twin, _ = open_sim(URL, link=link)
    for b in (board, twin):
        b.flip(Polarity.RESET)
        b.set_compensation(Axis.X, 700)
        b.set_compensation(Axis.Y, -300)
    sim.power_cycle()  # a brown-out: polarity SET, DAC codes 0, boot counter + 1
    before = board.resets_detected
    board.identify()
    assert board.resets_detected == before + 1
    assert board.get_state().polarity == Polarity.RESET
    assert board.get_state().dac_codes[:2] == (700, -300)
    assert board.read_raw(averaging=2) == twin.read_raw(averaging=2)


@pytest.mark.parametrize("link", ["serial", "i2c"])
def test_a_recovery_cut_short_by_a_lost_reply_is_finished_first(link: str) -> None:
    board, sim = open_sim(URL, link=link)
    twin, _ = open_sim(URL, link=link)
    for b in (board, twin):
        b.set_compensation(Axis.X, 500)
    sim.power_cycle()
    board._note_reset()  # as when the IDENTIFY of a recovery got no answer: the state is not back yet
    assert board.read_raw(averaging=2) == twin.read_raw(averaging=2)


def test_a_new_connection_is_never_answered_from_the_last_ones_cache(monkeypatch) -> None:
    # PROTOCOL.md R3.3-first-ping R3.2-host-seq
    """Two host processes, one after the other, on one board: the second starts with the first's seq
    (forced here, as a fixed start at 1 always did) and sends the first's last request again. Its
    first request, a PING with random bytes, replaced the board's cached reply, so the temperature
    is the board's present one, not the first process's 25 degC."""
    import secrets
    monkeypatch.setattr(secrets, "randbelow", lambda n: 100)
    with mock_process("--pty", "mock://?profile=ideal&temperature_c=25") as lines:
        port, control = lines[0], lines[1].split(" ", 1)[1]
        first = open_board(port, identify=False)
        assert first.read_temperature_c() == pytest.approx(25.0)
        first.close()
        assert _control(control, "set temperature_c 60").startswith("ok")
        second = open_board(port, identify=False)
        assert second.read_temperature_c() == pytest.approx(60.0)
        second.close()


@pytest.mark.parametrize("commands", [600, pytest.param(1200, marks=pytest.mark.slow)])
@pytest.mark.parametrize("link", ["serial", "i2c"])
def test_differential_soak_combined_faults_resets_every_7_no_wrong_value(link: str, commands: int) -> None:
    """Every command kind, identify() and a short stream, against a fault-free twin (bounded here: 600
    commands, 1200 in the slow tier; benchmarks/soak.py runs 100,000)."""
    result = soak(commands, link, "combined")
    assert result.wrong == 0, result.first_wrong
    assert result.resets_detected > commands // 12  # the resets did happen and were seen (one in 7 commands)
    assert result.succeeded > 0.9 * result.commands


@pytest.mark.parametrize("link", ["serial", "i2c"])
def test_differential_soak_moderate_faults_99_percent_succeed(link: str) -> None:
    result = soak(800, link, "moderate")
    assert result.wrong == 0, result.first_wrong
    assert result.succeeded >= 0.99 * result.commands
