"""``verify`` on a board with nothing to verify ends with exit 8 (README, "Exit codes": the board's stored
calibration cannot be used), one line naming the board and what to do; it was exit 6, which the README keeps for a
board that answered with an error reply, and this board answered nothing wrong."""

from __future__ import annotations

import pytest

from bench.cli import main


@pytest.mark.parametrize(("port", "says"), [
    ("mock://?profile=typical&seed=17", "holds no calibration to verify: calibrate it first"),
    ("mock://?profile=typical&seed=17&calibration_storage=false", "has no calibration storage"),
])
def test_verify_on_a_board_without_a_calibration_exits_8_in_one_line(port, says, capsys) -> None:
    code = main(["verify", "--port", port, "--stage", "mock"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 8, (code, err)
    assert len(err) == 1 and says in err[0] and "SIM-00000011" in err[0], err
    assert "Traceback" not in err[0]
