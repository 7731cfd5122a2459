"""A sensor flipped unprompted stays flipped until the next flip pulse (the simulator's physics).

The KMZ52's permalloy keeps the magnetisation it was given: a field against it along the easy axis, beyond
the upset field, or a disturbing pulse (``upset_flip_after``) turns it over, and only the next SET or RESET
pulse of the flip coil puts it back. Until then the bridge's output has the opposite sign (AN00022: the
output characteristic is inverted by flipping). Read through the real driver without flipping (READ_RAW):
the sign of x's level before the upset, after it (several readings), and after a SET pulse.
"""

from __future__ import annotations

import pytest

from firmware_protocol.messages import Axis, Polarity
from tests.conftest import open_sim

# an ideal board (no offset: the level's sign is the magnetisation's times the field's) heading east, so the
# x sensor (board x forward) reads a clear field; noise off, so nothing but the magnetisation turns the sign
BOARD = "mock://?profile=ideal&seed=3&heading_deg=300&noise_a_per_m=0"


def _x_level(board) -> float:
    return board.read_raw(axes=[Axis.X], averaging=4).level_code[0]


def _pulse_upset(board, sim) -> None:
    """Conversions 1 and 2 are clean; the third is the disturbing pulse (upset_flip_after=3)."""
    _x_level(board)


def _field_upset(board, sim) -> None:
    """A magnet against the magnetisation, well beyond the upset field, for one reading, then taken away."""
    sim.env.magnet_a_per_m = -4 * sim.params.upset_field_a_per_m
    _x_level(board)
    sim.env.magnet_a_per_m = 0.0


@pytest.mark.parametrize("url, upset", [(BOARD + "&upset_flip_after=3", _pulse_upset), (BOARD, _field_upset)],
                         ids=["disturbing pulse", "strong field"])
def test_an_upset_sensor_reads_inverted_until_the_next_flip_pulse(url: str, upset) -> None:
    board, sim = open_sim(url)
    board.flip(Polarity.SET)
    before = _x_level(board)
    _x_level(board)
    assert abs(before) > 100, before  # a clear field, far from the noise
    upset(board, sim)
    after = [_x_level(board) for _ in range(3)]
    for level in after:  # persistent: every reading until a pulse, not just the one the upset happened in
        assert level == pytest.approx(-before, rel=0.02), (before, after)
    board.flip(Polarity.SET)
    assert _x_level(board) == pytest.approx(before, rel=0.02)
