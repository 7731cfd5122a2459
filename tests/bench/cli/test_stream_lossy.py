"""A stream over a line that corrupts most frames (issue 29): it ends within its --seconds plus one second
(it no longer waits out a drain for samples that never arrive whole) and exits 3 (README, "Exit codes":
the link failed) with one line saying how little arrived, instead of 0 having received nothing."""

from __future__ import annotations

import json

from bench.cli import main


def test_a_stream_that_receives_less_than_half_ends_on_time_and_fails(capsys) -> None:
    # on simulated time: the drain's end is the board's clock's (a loaded host's decoding cost no longer counts)
    code = main(["stream", "--port", "mock://?byte_corrupt_rate=0.01&seed=2&simulated_time=true", "--seconds", "1",
                 "--json"])
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert code == 3, err
    assert report["samples_received"] * 2 < report["board_sent"]  # the simulator's own count of what it sent
    assert report["seconds"] <= 1.0 + 1.0, report["seconds"]
    said = [line for line in err.splitlines() if "error" in line]
    assert len(said) == 1 and f"of the {report['board_sent']} samples the board sent" in said[0], err


def test_a_clean_stream_still_exits_0(capsys) -> None:
    code = main(["stream", "--port", "mock://?seed=2", "--seconds", "0.5", "--json"])
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert code == 0, err
    assert report["samples_received"] == report["board_sent"] > 0
