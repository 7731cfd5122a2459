"""Upsets caught from the first reading on (issue 16): a sensor that flips unprompted between the
two halves of a flip pair is re-measured, and flagged only if it stays suspect."""

from __future__ import annotations

import json

import pytest

from bench.cli import main
from bench.procedures.measure import read_field
from tests.conftest import open_sim

CLEAN = "mock://?profile=typical&seed=2&heading_deg=5"


def _headings(capsys, port: str) -> list[dict]:
    assert main(["heading", "--port", port, "--count", "4", "--json"]) == 0
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


@pytest.mark.parametrize("at", [1, 2, 3, 4, 5])
def test_the_issues_unprompted_flip_never_gives_a_wrong_heading_without_a_flag(capsys, at: int) -> None:
    """The command of issue 16 (upset_flip_after=2), and the upset at each other conversion of the
    first readings. The truth: the same board (same seed) without the upset."""
    truth = _headings(capsys, CLEAN)
    got = _headings(capsys, CLEAN + f"&upset_flip_after={at}")
    for t, g in zip(truth, got):
        assert "flags" in g
        wrong = abs((g["heading_deg"] - t["heading_deg"] + 180) % 360 - 180) > 0.5
        assert not wrong or "upset" in g["flags"], (at, g["heading_deg"], t["heading_deg"])


def test_the_text_output_names_a_flag(capsys) -> None:
    assert main(["heading", "--port", "mock://?profile=typical&magnet_a_per_m=3000&upset_field_a_per_m=1e6",
                 "--count", "1"]) == 0
    assert "ADC CLIPPED" in capsys.readouterr().out


def test_an_upset_in_a_later_reading_is_re_measured_not_returned() -> None:
    board, sim = open_sim(CLEAN + "&upset_flip_after=40")
    twin, twin_sim = open_sim(CLEAN)
    for _ in range(30):
        reading, truth = read_field(board, averaging=4), read_field(twin, averaging=4)
        assert not reading.upset
        assert reading.field_a_per_m == pytest.approx(truth.field_a_per_m, abs=0.2)
    assert sim.sensor.conversions == twin_sim.sensor.conversions + 2  # the upset pair, flipped and measured again
