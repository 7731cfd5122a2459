"""What the station page costs over `calibrate`: the same simulated boards through 4 fixtures, run by
`calibrate --fixture ... --boards N` and through the page's own API (StationApp: the progress
published to the browsers at every step, the history rebuilt from the database after every run).

    python benchmarks/station_page.py [--boards 3]

Both write their reports and record every run; the simulated boards are on the simulator's clock,
so the wall time is the host's own work. The last line printed is one JSON object: the wall time
of each, their ratio, the messages the page published per run and the time of one history rebuild.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.cli import main as cli_main  # noqa: E402
from bench.cli.context import open_port, open_stage  # noqa: E402
from bench.cli.station_cmds import Fixture  # noqa: E402
from bench.station.limits import load_limits  # noqa: E402
from bench.station.results import ResultsStore  # noqa: E402
from bench.web.station import StationApp  # noqa: E402

PORT = "mock://?profile=typical&seed={n}"


def run_cli(tmp: Path, fixtures: int, boards: int) -> float:
    argv = ["calibrate", "--db", f"sqlite:///{tmp / 'cli.sqlite'}", "--out", str(tmp / "cli"), "--boards", str(boards)]
    for k in range(fixtures):
        argv += ["--fixture", PORT.replace("seed={n}", f"seed={k}{{n}}") + "=mock"]
    started = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        cli_main(argv)
    return time.perf_counter() - started


def run_page(tmp: Path, fixtures: int, boards: int) -> tuple[float, int, float]:
    store = ResultsStore(f"sqlite:///{tmp / 'page.sqlite'}")
    fx = [Fixture(str(k + 1), PORT.replace("seed={n}", f"seed={k}{{n}}"), "mock") for k in range(fixtures)]
    settings = {"station_id": "station", "operator": "", "capture_steps": 36, "mode": None}
    app = StationApp(fx, load_limits(), store, tmp / "page", settings, open_port,
                     lambda spec, board: open_stage(spec, board, connect=False))
    published = 0
    put = app.feed.put

    def counting_put(topic: str, value: object) -> None:
        nonlocal published
        published += 1
        put(topic, value)

    app.feed.put = counting_put  # type: ignore[method-assign]
    started = time.perf_counter()
    for _ in range(boards):
        for f in fx:
            app.start(f.name, "bench", "")
        for f in fx:
            while app.fixtures[f.name].state == "running":
                time.sleep(0.005)
    wall = time.perf_counter() - started
    t = time.perf_counter()
    app.refresh_history()
    history_s = time.perf_counter() - t
    store.close()
    return wall, published, history_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--boards", type=int, default=3, help="boards per fixture")
    args = parser.parse_args()
    fixtures = 4
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cli_s = run_cli(tmp, fixtures, args.boards)
        page_s, published, history_s = run_page(tmp, fixtures, args.boards)
    runs = fixtures * args.boards
    print(json.dumps({"fixtures": fixtures, "boards": runs, "calibrate_s": round(cli_s, 2),
                      "page_s": round(page_s, 2), "page_over_calibrate": round(page_s / cli_s, 3),
                      "messages_per_run": round(published / runs, 1), "history_rebuild_s": round(history_s, 4)}))


if __name__ == "__main__":
    main()
