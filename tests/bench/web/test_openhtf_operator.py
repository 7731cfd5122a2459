"""The OpenHTF station as an operator runs it (issue 32): each board started by OpenHTF's own
prompt_for_test_start, answered by a scan on the terminal or in OpenHTF's station web UI (its Angular
front end ships in the openhtf wheel), and the scanned label held against the board's serial number."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest

from .watched import WAIT_S, Watched

if os.environ.get("CI") == "true":
    import openhtf  # noqa: F401
else:
    pytest.importorskip("openhtf", reason="OpenHTF is not installed: pip install -e '.[openhtf]' (or '.[dev]')")

ROOT = Path(__file__).resolve().parents[3]
EXAMPLE = ROOT / "examples" / "openhtf_station.py"
PROMPT = "Scan the board's label"
# seed N gives the simulated board the serial number SIM- and N in hex: the truth a label is held against
SEED, SERIAL = 3, "SIM-00000003"


class Station(Watched):
    """The example in its own process, stdin a pseudo-terminal (OpenHTF prompts on a terminal only)."""

    def __init__(self, tmp: Path, *extra: str) -> None:
        self.master, slave = os.openpty()
        self.records = tmp / "records"
        super().__init__([sys.executable, str(EXAMPLE), "--port", f"mock://?profile=typical&seed={SEED}",
                          "--records", str(self.records), "--prompt", *extra], stdin=slave,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"}, cwd=tmp)
        os.close(slave)

    def scan(self, label: str) -> None:
        time.sleep(0.3)  # the prompt flushes the terminal's input when it opens
        os.write(self.master, f"{label}\n".encode())

    def close(self) -> int:
        try:
            return self.proc.wait(timeout=WAIT_S)
        finally:
            self.kill()
            os.close(self.master)

    def record(self) -> dict:
        (path,) = self.records.glob("*.json")
        return json.loads(path.read_text())


@pytest.mark.parametrize(("label", "outcome"), [(SERIAL, "PASS"), ("SIM-0000000F", "ERROR")],
                         ids=["its own label", "another board's label"])
def test_a_board_starts_when_its_label_is_scanned_at_the_prompt(tmp_path, label: str, outcome: str) -> None:
    station = Station(tmp_path)
    station.wait_for(PROMPT)
    station.scan(label)
    code = station.close()
    record = station.record()
    assert record["outcome"] == outcome, station.text()
    assert record["dut_id"] == (SERIAL if outcome == "PASS" else label)
    assert [p["name"] for p in record["phases"]][0] == "trigger_phase"  # OpenHTF's own start trigger
    if outcome == "PASS":
        assert code == 0
    else:  # the wrong board: nothing calibrated, both serials named
        assert code == 7
        details = json.dumps(record["outcome_details"])
        assert label in details and SERIAL in details and "nothing was calibrated" in details
        assert "calibration.json" not in json.dumps(record["phases"])


def test_the_operator_answers_in_openhtfs_station_web_ui(browser, tmp_path) -> None:
    station = Station(tmp_path, "--station-ui", "0")
    url = station.wait_for(r"OpenHTF station UI: (http://127\.0\.0\.1:\d+/)").group(1)
    page = browser.new_page()
    try:
        page.goto(url)
        page.get_by_text(PROMPT).first.wait_for(timeout=WAIT_S * 1000)  # the prompt, in OpenHTF's own page
        field = page.locator("input[type='text'], input:not([type])").first
        field.fill(SERIAL)
        field.press("Enter")  # as a barcode scanner ends its label
        station.wait_for(rf"PASS {SERIAL}: ")
        # the page's history lists the record (the station server reads the records folder)
        page.get_by_text(SERIAL).first.wait_for(timeout=WAIT_S * 1000)
    finally:
        page.close()
    assert station.close() == 0
    assert station.record()["dut_id"] == SERIAL
    assert "Traceback" not in station.text(), station.text()
