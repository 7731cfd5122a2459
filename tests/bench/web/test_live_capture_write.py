"""'Write to board' on the live capture page (issue 32): offered only once every gate passed, guarded by a
one-time code printed on the terminal and by the page's origin, written as `cal write` writes; the board
then holds a calibration that gives the simulator's true heading."""

from __future__ import annotations

import json
import signal
import sys
import urllib.error
import urllib.request
from pathlib import Path

from tests.conftest import run_cli, wrap_deg

from .watched import WAIT_S, Watched


class Capture(Watched):
    def __init__(self, tmp: Path, port: str, *extra: str) -> None:
        super().__init__([sys.executable, "-m", "bench", "capture", "--port", port, "--csv", str(tmp / "turn.csv"),
                          "--live", "--bind", "127.0.0.1:0", *extra])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        self.proc.wait(timeout=30)


def _post(url: str, body: dict, origin: str | None = None) -> tuple[int, str]:
    headers = {"Content-Type": "application/json", **({"Origin": origin} if origin else {})}
    request = urllib.request.Request(url, data=json.dumps(body).encode(), headers=headers, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=30) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def test_the_page_writes_the_passing_fit_into_the_board(browser, tmp_path, capsys) -> None:
    nvm = tmp_path / "board.nvm"
    port = f"mock://?profile=typical&seed=6&nvm_file={nvm}"
    run = Capture(tmp_path, port, "--stage", "mock")
    try:
        url = run.wait_for(r"live capture page: (http://\S+)").group(1)
        page = browser.new_page()
        page.goto(url)
        code = run.wait_for(r"with the code (\d{4}-\d{4})").group(1)
        page.locator("#write:not([hidden])").wait_for(timeout=WAIT_S * 1000)
        assert "none moved" in page.locator("#moved").inner_text()
        # a wrong code, and the right code from another site's page: refused, nothing written
        page.fill("#writecode", "0000-0000" if code != "0000-0000" else "1111-1111")
        page.click("#writebtn")
        page.locator("#writemsg.refused").wait_for(timeout=30_000)
        assert "not the code" in page.locator("#writemsg").inner_text()
        status, text = _post(url + "api/write", {"code": code}, origin="http://attacker.example")
        assert status == 403 and "another site" in text
        _, out, _ = run_cli(capsys, "cal", "show", "--port", port, "--json")
        assert json.loads(out)["calibration"] is None
        # the code from the terminal, through the page: written and read back
        page.fill("#writecode", code)
        page.click("#writebtn")
        page.locator("#writemsg.written").wait_for(timeout=WAIT_S * 1000)
        assert "read back identical" in page.locator("#writemsg").inner_text()
        page.locator("#writebtn[disabled]").wait_for(state="attached", timeout=30_000)  # the page knows it is written
        status, text = _post(url + "api/write", {"code": code})
        assert status == 409 and "written already" in text  # once
        page.close()
    finally:
        run.stop()
    # the board holds it, and headings through it are the simulator's true ones
    code_, out, err = run_cli(capsys, "cal", "show", "--port", port, "--json")
    assert code_ == 0 and json.loads(out)["model"], err
    for true_deg in (30.0, 200.0):
        code_, out, err = run_cli(capsys, "heading", "--port", f"{port}&heading_deg={true_deg}", "--count", "1",
                                  "--json")
        reading = json.loads(out)
        assert code_ == 0 and reading["calibration"] == "board", err
        assert abs(float(wrap_deg(reading["heading_deg"] - true_deg))) < 1.0, reading


def test_no_write_is_offered_when_a_gate_fails(browser, tmp_path) -> None:
    run = Capture(tmp_path, "mock://?profile=typical&seed=6", "--stage", "mock", "--steps", "8")  # too few
    try:
        url = run.wait_for(r"live capture page: (http://\S+)").group(1)
        page = browser.new_page()
        page.goto(url)
        run.wait_for(r"capture: done")
        page.locator("body[data-state='done']").wait_for(timeout=WAIT_S * 1000)
        assert page.locator("#write").is_hidden()
        status, text = _post(url + "api/write", {"code": "0000-0000"})
        assert status == 409 and "not offered" in text
        page.close()
    finally:
        run.stop()
    assert "with the code" not in run.text()
