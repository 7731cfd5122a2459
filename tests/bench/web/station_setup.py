"""A station of simulated fixtures served in this process (tests and the screenshot script)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.cli.context import open_port, open_stage
from bench.cli.station_cmds import Fixture
from bench.station.limits import load_limits
from bench.station.results import ResultsStore
from bench.web.app import station_asgi
from bench.web.server import Bind, ServerThread, listen
from bench.web.station import StationApp

# one simulated board per verdict: a typical board (PASS), a dead flip coil (FAIL: the flip effect),
# a board whose port goes away during the capture (ERROR: the link, not the board), and a fixture
# turned by hand, where the operator aborts while the page asks for the first turn (ABORTED)
FIXTURES = (
    Fixture("1", "mock://?profile=typical&seed={n}&serial_number={serial}", "mock"),
    Fixture("2", "mock://?profile=typical&seed=7&flip_coil=dead&serial_number={serial}", "mock"),
    Fixture("3", "mock://?profile=typical&seed=8&unplug_after=150&serial_number={serial}", "mock"),
    Fixture("4", "mock://?profile=typical&seed=9&serial_number={serial}", "manual"),
)


@dataclass
class Station:
    url: str
    app: StationApp
    store: ResultsStore
    reports: Path


@contextmanager
def serve_station(tmp: Path, fixtures: tuple[Fixture, ...] = FIXTURES, token: str | None = None,
                  station_id: str = "line-1") -> Iterator[Station]:
    store = ResultsStore(f"sqlite:///{tmp / 'results.sqlite'}")
    reports = tmp / "reports"
    settings: dict[str, Any] = {"station_id": station_id, "operator": "", "capture_steps": 36, "mode": None}
    app = StationApp(list(fixtures), load_limits(), store, reports, settings, open_port,
                     lambda spec, board: open_stage(spec, board, connect=False))
    server = ServerThread(station_asgi(app, token, reports), listen(Bind("127.0.0.1", 0)))
    with server:
        yield Station(f"http://127.0.0.1:{server.port}/", app, store, reports)
    store.close()
