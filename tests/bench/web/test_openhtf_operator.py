"""The OpenHTF station as an operator runs it (issue 32): each board started by OpenHTF's own
prompt_for_test_start, answered by a scan on the terminal or in OpenHTF's station web UI (its Angular
front end ships in the openhtf wheel), and the scanned label held against the board's serial number."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

if os.environ.get("CI") == "true":
    import openhtf  # noqa: F401
else:
    pytest.importorskip("openhtf", reason="OpenHTF is not installed: pip install -e '.[openhtf]' (or '.[dev]')")

ROOT = Path(__file__).resolve().parents[3]
EXAMPLE = ROOT / "examples" / "openhtf_station.py"
PROMPT = "Scan the board's label"
# seed N gives the simulated board the serial number SIM- and N in hex: the truth a label is held against
SEED, SERIAL = 3, "SIM-00000003"
WAIT_S = 120.0  # ceilings for a loaded machine, never timing assertions


class Station:
    """The example in its own process, stdin a pseudo-terminal (OpenHTF prompts on a terminal only)."""

    def __init__(self, tmp: Path, *extra: str) -> None:
        self.master, slave = os.openpty()
        self.records = tmp / "records"
        self.proc = subprocess.Popen(
            [sys.executable, str(EXAMPLE), "--port", f"mock://?profile=typical&seed={SEED}", "--records",
             str(self.records), "--prompt", *extra], stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"}, cwd=tmp, text=True)
        os.close(slave)
        self.out: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.out.append(line)

    def text(self) -> str:
        return "".join(self.out)

    def wait_for(self, pattern: str) -> re.Match[str]:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            if m := re.search(pattern, self.text()):
                return m
            if self.proc.poll() is not None:
                time.sleep(0.2)
                if m := re.search(pattern, self.text()):
                    return m
                break
            time.sleep(0.05)
        pytest.fail(f"the station never printed /{pattern}/; it printed:\n{self.text()}")

    def scan(self, label: str) -> None:
        time.sleep(0.3)  # the prompt flushes the terminal's input when it opens
        os.write(self.master, f"{label}\n".encode())

    def close(self) -> int:
        try:
            return self.proc.wait(timeout=WAIT_S)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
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
