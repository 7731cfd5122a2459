"""Ctrl-C on `compass-bench station serve` with a run in progress (issue 32): no new boards, the running
board stops at its next step and is recorded ABORTED, the page shows that verdict as it is recorded and
then "station stopped" (not "reconnecting"), and the server exits soon after its last record. A second
Ctrl-C interrupts the step in progress, and the run is still recorded whole. The server is a real process,
stopped by a real SIGINT."""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import pytest

from bench.station.results import ResultsStore

from .test_station_page import VERDICT_WAIT_MS, _card, _start
from .watched import Watched

SHOWN_AFTER_RECORD_S = 2.0  # the bounds (32, "Done when"), far above what it takes
EXIT_AFTER_RECORD_S = 3.0


class Server(Watched):
    """station serve in its own process."""

    def __init__(self, tmp: Path, *fixtures: str) -> None:
        argv = [sys.executable, "-m", "bench", "station", "serve", "--db", f"sqlite:///{tmp / 'results.sqlite'}",
                "--out", str(tmp / "reports"), "--bind", "127.0.0.1:0"]
        for spec in fixtures:
            argv += ["--fixture", spec]
        self.db = f"sqlite:///{tmp / 'results.sqlite'}"
        self.tmp = tmp
        super().__init__(argv)


@pytest.fixture
def server_factory(tmp_path):
    made: list[Server] = []

    def make(*fixtures: str) -> Server:
        made.append(Server(tmp_path, *fixtures))
        return made[-1]
    yield make
    for server in made:
        server.kill()


def _open(browser, server: Server):
    _, m = server.wait_line(r"station page.*: (http://\S+)")
    page = browser.new_page()
    page.goto(m.group(1))
    page.locator("#conn.up").wait_for()
    return page


def test_ctrl_c_records_the_running_board_shows_it_and_exits(browser, console, server_factory) -> None:
    server = server_factory("mock://?profile=typical&seed=2&serial_number={serial}=mock",
                            "mock://?profile=typical&seed=3&serial_number={serial}=manual")
    page = _open(browser, server)
    console.watch(page)
    _start(page, "1", "CB-0001")  # a board through: its verdict must still be there after the stop
    _card(page, "1").locator(".verdict:not([hidden])").wait_for(timeout=VERDICT_WAIT_MS)
    _start(page, "2", "CB-0002")  # the hand-turned fixture waits for the operator: a run in progress
    _card(page, "2").locator(".prompt:not([hidden])").wait_for(timeout=VERDICT_WAIT_MS)

    server.proc.send_signal(signal.SIGINT)
    try:
        _card(page, "2").locator(".verdict:not([hidden])").wait_for(timeout=VERDICT_WAIT_MS)
    except Exception:
        pytest.fail(f"the page showed no verdict for the stopped run; the server printed:\n{server.text()}")
    shown_at = time.monotonic()
    recorded_at, m = server.wait_line(r"fixture 2: board CB-0002 (\w+), recorded as run (\d+)")
    code = server.proc.wait(timeout=30)
    exited_at = time.monotonic()
    server.reader.join(5)

    print(f"shown {shown_at - recorded_at:+.2f} s, exited {exited_at - recorded_at:+.2f} s after the record")
    assert m.group(1) == "ABORTED"
    assert shown_at - recorded_at <= SHOWN_AFTER_RECORD_S, (shown_at - recorded_at, server.text())
    assert exited_at - recorded_at <= EXIT_AFTER_RECORD_S, (exited_at - recorded_at, server.text())
    assert code == 130, server.text()
    # the page: the verdicts as recorded, then "station stopped", never "reconnecting"
    page.locator("#conn.stopped").wait_for(timeout=5_000)
    assert page.locator("#conn").inner_text() == "station stopped"
    assert _card(page, "2").locator(".verdict").inner_text() == "ABORTED"
    assert _card(page, "1").locator(".verdict").inner_text() in ("PASS", "MARGINAL")
    assert _card(page, "1").locator("input.serial").is_disabled()  # no new boards
    page.wait_for_timeout(1500)  # an EventSource would reconnect within its retry time (about 1 s)
    assert "reconnecting" not in page.locator("#conn").inner_text()
    store = ResultsStore(server.db, read_only=True)
    runs = {r["board_serial"]: r for r in store.runs()}
    store.close()
    assert runs["CB-0002"]["verdict"] == "ABORTED" and int(m.group(2)) == runs["CB-0002"]["id"]
    assert runs["CB-0002"]["error"].endswith("stopped by the operator")
    text = server.text()
    assert "Traceback" not in text and "CancelledError" not in text and "graceful shutdown" not in text, text
    assert "station stopped" in text
    page.close()
    assert console.errors == []


def test_a_second_ctrl_c_interrupts_the_step_and_the_run_is_still_recorded_whole(browser, server_factory) -> None:
    # every reply of this board takes 150 ms: its capture step takes half a minute
    server = server_factory("mock://?profile=typical&seed=4&stall_ms=150&serial_number={serial}=mock")
    page = _open(browser, server)
    _start(page, "1", "CB-0003")
    page.wait_for_function("() => document.querySelector(\"section.card[data-fixture='1'] .steps span.now\")"
                           "?.textContent === 'capture'", timeout=VERDICT_WAIT_MS)
    server.proc.send_signal(signal.SIGINT)
    server.wait_line(r"stopping the station")
    server.proc.send_signal(signal.SIGINT)  # at once: the step in progress is interrupted where it is
    server.wait_line(r"stopping at once")
    _, m = server.wait_line(r"fixture 1: board CB-0003 (\w+), recorded as run (\d+)")
    code = server.proc.wait(timeout=30)
    assert m.group(1) == "ABORTED" and code == 130, server.text()
    # recorded whole, as any run: its verdict, the step it stopped in, its report, and the page told
    store = ResultsStore(server.db, read_only=True)
    (run,) = store.runs()
    store.close()
    assert run["verdict"] == "ABORTED" and run["failed_step"] == "capture"
    assert run["calibration_state"] == "none"  # a new simulated board holds no record, and none was written
    assert list((server.tmp / "reports").glob("CB-0003-*.html"))
    page.locator("#conn.stopped").wait_for(timeout=5_000)
    assert _card(page, "1").locator(".verdict").inner_text() == "ABORTED"
    assert "Traceback" not in server.text(), server.text()
    page.close()
