"""A simulated tumble can turn the board over: every direction of the field is visited, so an
ellipsoid fit accepts it (a hand limited to +-90 deg pitch and roll never sees the field from
above the board, and the coverage gate refused every simulated free tumble)."""

from __future__ import annotations

import json

from bench.cli import EXIT_OK, main

# simulated time (host and board on one clock in process): the 160 attitudes' settling and conversions cost no real time
URL = "mock://?profile=typical&axes=xyz&accelerometer=true&seed=5&simulated_time=true"
EARTH_FIELD_A_PER_M = 48.0  # the simulator's earth field (mocks/config.py, the note's Hamburg figure)


def _capture(capsys, tmp_path, tumble_deg: str) -> tuple[int, dict]:
    code = main(["capture", "--port", URL, "--stage", "mock", "--free", "--tumble-deg", tumble_deg,
                 "--steps", "160", "--csv", str(tmp_path / f"tumble{tumble_deg}.csv"), "--json"])
    out = capsys.readouterr().out.strip().splitlines()
    return code, json.loads(out[-1]) if out else {}


def test_a_tumble_of_180_deg_covers_the_sphere_and_fits_the_earth_field(capsys, tmp_path) -> None:
    code, result = _capture(capsys, tmp_path, "180")
    assert code == EXIT_OK, result
    assert result["coverage"] >= 0.8  # the fit's coverage gate
    assert result["fit_model"] == "ELLIPSOID_ALIGNED"
    assert abs(result["field_strength"] / EARTH_FIELD_A_PER_M - 1) < 0.05  # soft iron scales it a little


def test_a_tumble_of_90_deg_is_still_a_cap(capsys, tmp_path) -> None:
    _, result = _capture(capsys, tmp_path, "90")
    assert result["coverage"] < 0.8  # upright attitudes only: the field is never seen from above the board
    assert result["fit_refused_cause"] == "partial_coverage"


def test_a_tumble_past_180_deg_is_refused(capsys) -> None:
    code = main(["capture", "--port", URL, "--stage", "mock", "--free", "--tumble-deg", "181", "--csv", "x.csv"])
    assert code == 2
    assert "must be within 0..180 degrees" in capsys.readouterr().err
