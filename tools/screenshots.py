"""Regenerate the PNGs the docs show (docs/img/): the station page, the live capture, the board
report and the station summary report, each from simulated boards, in headless Chromium.

    python -m tools.screenshots [--out docs/img] [--chromium /usr/bin/chromium]

Needs the dev extra (playwright) and a Chromium from the distribution; nothing is downloaded.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# a fixture has settled with this board: its card shows the verdict of this serial (not the last board's)
SETTLED = """([name, serial]) => {
  const card = document.querySelector(`section.card[data-fixture='${name}']`);
  const board = card.querySelector('b.board');
  return card.dataset.state === 'done' && board && board.textContent === serial;
}"""


def _station(context, tmp: Path, out: Path) -> tuple[Path, Path]:
    """Five boards through four fixtures (a second PASS for the charts' sake), the page shot at the end."""
    from bench.reports.report import station_report
    from bench.station.results import summarise
    from tests.bench.web.station_setup import serve_station

    with serve_station(tmp) as station:
        page = context.new_page()
        page.goto(station.url)
        page.locator("#conn.up").wait_for()
        page.fill("#operator", "ana")
        page.locator("#operator").dispatch_event("change")

        def run(name: str, serial: str) -> None:
            card = page.locator(f"section.card[data-fixture='{name}']")
            card.locator("input.serial").fill(serial)
            card.locator("input.serial").press("Enter")

        def settled(name: str, serial: str) -> None:
            page.wait_for_function(SETTLED, arg=[name, serial], timeout=120_000)

        for k in range(1, 7):  # history: several boards through the good fixture
            run("1", f"CB-{k:04d}")
            settled("1", f"CB-{k:04d}")
            page.wait_for_timeout(300)
        run("2", "CB-0101")
        run("3", "CB-0102")
        settled("2", "CB-0101")
        settled("3", "CB-0102")
        run("4", "CB-0103")
        page.locator("section.card[data-fixture='4'] .prompt:not([hidden])").wait_for()
        run("1", "CB-0007")
        settled("1", "CB-0007")
        run("1", "CB-0008")  # shot while this one runs: live progress beside the verdicts
        page.locator("section.card[data-fixture='1'] .steps span.now").wait_for()
        page.wait_for_timeout(400)
        page.screenshot(path=str(out / "station-page.png"), full_page=True)
        page.set_viewport_size({"width": 390, "height": 844})  # the same page on a phone: the cards stacked
        page.wait_for_timeout(300)
        page.screenshot(path=str(out / "station-page-phone.png"))
        page.set_viewport_size({"width": 1400, "height": 900})
        settled("1", "CB-0008")
        page.locator("section.card[data-fixture='4'] button.abort").click()
        settled("4", "CB-0103")
        page.close()
        rows = station.store.runs()
        summary_path = station_report(summarise(rows), rows, tmp / "station-summary.html")
        board = sorted(station.reports.glob("CB-0007-*.html"))[0]
    return board, summary_path


def _report(context, path: Path, png: Path, max_height: int = 2000) -> None:
    """The report's first ``max_height`` pixels (the station summary's charts go on for pages)."""
    page = context.new_page()
    page.goto(path.as_uri())
    page.wait_for_timeout(300)
    height = min(int(page.evaluate("document.documentElement.scrollHeight")), max_height)
    page.screenshot(path=str(png), full_page=True, clip={"x": 0, "y": 0, "width": 1400, "height": height})
    page.close()


def _live_capture(context, out: Path, name: str, port: str, count: int, max_tilt_deg: float) -> None:
    """A simulated board turned by the simulated hand, watched live; shot when the capture ends."""
    from bench.cli.cal_cmds import capture_fit
    from bench.cli.context import open_port, open_stage
    from bench.procedures.capture import capture_free
    from bench.web.app import capture_asgi
    from bench.web.live_capture import LiveCapture
    from bench.web.server import Bind, ServerThread, listen

    live = LiveCapture(f"{name}.csv", capture_fit)
    with ServerThread(capture_asgi(live, None), listen(Bind("127.0.0.1", 0))) as server:
        page = context.new_page()
        page.goto(f"http://127.0.0.1:{server.port}/")
        page.locator("#conn.up").wait_for()
        with open_port(port) as board:
            stage = open_stage("mock", board)
            live.run(lambda: capture_free(board, count, stage=stage, max_tilt_deg=max_tilt_deg,
                                          progress=live.progress, into=live.capture))
        live.finish({})
        page.locator("body[data-state='done']").wait_for()
        page.wait_for_timeout(500)
        page.screenshot(path=str(out / f"{name}.png"), full_page=True)
        page.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(REPO / "docs" / "img"))
    parser.add_argument("--chromium", default="/usr/bin/chromium")
    args = parser.parse_args(argv)
    from playwright.sync_api import sync_playwright

    sys.path.insert(0, str(REPO))
    from tests.bench.web.conftest import CHROMIUM_ARGS
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="compass-shots-"))
    started = time.monotonic()
    try:
        with sync_playwright() as p:
            context = p.chromium.launch_persistent_context(str(tmp / "profile"), executable_path=args.chromium,
                                                           headless=True, args=CHROMIUM_ARGS,
                                                           viewport={"width": 1400, "height": 900})
            board, summary = _station(context, tmp, out)
            _report(context, board, out / "board-report.png", 1900)
            _report(context, summary, out / "station-summary.png", 2600)
            _live_capture(context, out, "live-capture", "mock://?profile=typical&axes=xyz&accelerometer=true&seed=2",
                          240, 90.0)
            _live_capture(context, out, "live-capture-level", "mock://?profile=typical&seed=3", 200, 0.0)
            context.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for name in ("station-page", "station-page-phone", "live-capture", "live-capture-level", "board-report",
                 "station-summary"):
        print(out / f"{name}.png")
    print(f"screenshots: {time.monotonic() - started:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
