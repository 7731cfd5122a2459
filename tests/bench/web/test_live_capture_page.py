"""capture --live in a real browser: the command serves the page, the capture starts when it is opened,
the readings, cells and gates appear, and a capture turned by hand stops once every gate passes."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import urllib.request

WAIT_MS = 60_000


def _live_command(tmp_path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "bench", "capture", "--port", "mock://?profile=typical&seed=3",
                             "--stage", "mock", "--free", "--steps", "300", "--csv", str(tmp_path / "free.csv"),
                             "--live", "--bind", "127.0.0.1:0", "--json", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _url(proc: subprocess.Popen) -> str:
    for line in proc.stderr:
        if line.startswith("live capture page: "):
            return line.split(": ", 1)[1].strip()
    raise AssertionError(f"no address printed; exit {proc.wait()}")


def test_live_capture_stops_when_every_gate_passes(browser, console, tmp_path) -> None:
    proc = _live_command(tmp_path)
    try:
        url = _url(proc)
        page = browser.new_page()
        console.watch(page)
        page.goto(url)
        page.locator("body[data-state='done']").wait_for(timeout=WAIT_MS)
        status = page.locator("#status").inner_text()
        assert "every gate passed after" in status
        with open(tmp_path / "free.csv", newline="") as f:  # what the command wrote, read back as a file
            rows = [r for r in csv.reader(line for line in f if not line.startswith("#"))][1:]
        n = len(rows)
        assert 12 <= n < 300 and f"after {n} readings" in status  # stopped early, once the gates passed
        assert page.locator("#count").inner_text().startswith(f"{n}")
        assert page.locator("#xy svg circle.raw").count() == n
        gates = page.locator("#gates tbody tr")
        assert gates.count() >= 5 and page.locator("#gates td.no").count() == 0
        # the fit's field against the simulator's truth: the horizontal part of 48 A/m at 67 deg inclination
        fit_text = page.locator("#fit").inner_text()
        strength = float(fit_text.split("field ")[1].split(" A/m")[0])
        assert math.isclose(strength, 48.0 * math.cos(math.radians(67.0)), rel_tol=0.05), fit_text
        # the cells lit: every 15 deg sector about the fitted centre that holds a reading of the file
        state = json.loads(urllib.request.urlopen(url + "api/state").read())
        cx, cy = state["fit"]["offset"]
        sectors = {int(math.degrees(math.atan2(float(r[1]) - cy, float(r[0]) - cx)) % 360 // 15) for r in rows}
        assert page.locator("#cells div").count() == 24
        assert page.locator("#cells div.on").count() == len(sectors)
        assert page.locator("#covtext").inner_text().startswith(f"{len(sectors)} of 24")
        page.close()
    finally:
        proc.send_signal(signal.SIGINT)  # the page stays up until Ctrl-C; then the command ends normally
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    data = json.loads(out.strip().splitlines()[-1])
    assert data["rows"] == n and data["fit_model"] == "ELLIPSE"
    assert console.errors == []
