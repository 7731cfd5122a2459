"""An OpenHTF station that calibrates a KMZ52 compass board with kmz-compass-bench's procedure.

Written as an OpenHTF station is: a plug for the board (bench.integrations.openhtf_plug.CompassBoardPlug,
configured through OpenHTF's configuration), the station's steps as phases with measurements and
validators from the limits TOML, and OpenHTF's own JSON output callback writing one test record
per board. Needs the extra: pip install -e '.[openhtf]'.

    python examples/openhtf_station.py --port 'mock://?profile=typical&seed=3' --stage mock --records records/
    python examples/openhtf_station.py --port /dev/ttyUSB0 --stage grbl:/dev/ttyACM0 --records records/

As a line runs it, with an operator: ``--prompt`` starts each board with OpenHTF's own start trigger
(``prompt_for_test_start``): the operator scans the board's label (a barcode scanner types it and ends
with Enter), and a board whose own serial number differs from its label is not calibrated (ERROR, both
named). ``--station-ui PORT`` serves OpenHTF's station web UI (its prompts, phases, measurements and
history of records) on 127.0.0.1:PORT (0: a free port; the address is printed), where the operator answers
the prompt in the browser; ``--boards N`` runs N boards one after the other.

    python examples/openhtf_station.py --port 'mock://?profile=typical&seed={n}' --prompt --station-ui 8082 --boards 3

Exit code as compass-bench calibrate's: 0 PASS (MARGINAL included: the record says marginal), 1 FAIL,
7 ERROR, 130 ABORTED, 2 for a bad argument. Prints the record's path.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

EXIT_CODES = {"PASS": 0, "FAIL": 1, "ERROR": 7, "TIMEOUT": 7, "ABORTED": 130}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", required=True, help="the board: a serial port, i2c:BUS[:ADDR] or mock://...")
    p.add_argument("--stage", default="mock", help="the turntable: mock, manual or grbl:PORT (default mock)")
    p.add_argument("--limits", help="limits TOML (default: the shipped default limits)")
    p.add_argument("--records", default="openhtf-records", help="folder for the JSON test records")
    p.add_argument("--station-id", default="station")
    p.add_argument("--operator", default="")
    p.add_argument("--steps", type=int, default=36, help="turntable steps of the capture (default 36)")
    p.add_argument("--open-loop", action="store_true", help="measure open loop even where the board has coils")
    p.add_argument("--prompt", action="store_true", help="start each board when the operator scans its label "
                   "(OpenHTF's prompt_for_test_start); the label must be the board's serial number")
    p.add_argument("--station-ui", type=int, metavar="PORT", help="serve OpenHTF's station web UI on "
                   "127.0.0.1:PORT (0: any free port) and answer the prompt there")
    p.add_argument("--boards", type=int, default=1, metavar="N", help="boards to run, one after the other "
                   "(default 1; {n} in --port is the board's number)")
    return p.parse_args(argv)


PROMPT = "Scan the board's label (or type its serial number), then Enter"


class _NoMulticast:
    """OpenHTF's station server announces itself to dashboards by multicast; this station has none to find
    it (its address is printed), so it sends nothing beyond loopback."""

    address, port = "none (no multicast)", 0

    def start(self) -> None:
        pass

    def stop(self, timeout_s: float = 0) -> None:
        pass


def _station_server(port: int, history: Path) -> Any:
    """OpenHTF's station server (its web UI and REST endpoints) on 127.0.0.1:PORT, records shown from ``history``."""
    import tornado.netutil
    from openhtf.output.servers import station_server, web_gui_server
    from openhtf.util import configuration

    bind_every_interface = web_gui_server.bind_port

    def bind_loopback(requested: int) -> Any:  # OpenHTF 1.6.3 binds every interface: loopback only here
        sockets = tornado.netutil.bind_sockets(requested, address="127.0.0.1")
        return sockets, int(sockets[0].getsockname()[1])

    configuration.CONF.load(station_server_port=port)
    web_gui_server.bind_port = bind_loopback
    try:
        server = station_server.StationServer(history_path=str(history))
    finally:
        web_gui_server.bind_port = bind_every_interface
    server.station_multicast = _NoMulticast()
    return server


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        import openhtf as htf
        from openhtf.output.callbacks import json_factory
        from openhtf.util import configuration
    except ImportError:
        print("openhtf_station: needs OpenHTF: pip install 'kmz-compass-bench[openhtf]'", file=sys.stderr)
        return 2
    from bench.integrations.openhtf_plug import station_phases
    from bench.station.limits import LimitsError, load_limits

    try:
        limits = load_limits(args.limits)
    except LimitsError as exc:
        print(f"openhtf_station: {exc}", file=sys.stderr)
        return 2
    records = Path(args.records)
    records.mkdir(parents=True, exist_ok=True)
    configuration.CONF.load(compass_port=args.port, compass_stage=args.stage, compass_station_id=args.station_id,
                            compass_operator=args.operator, compass_capture_steps=args.steps,
                            compass_open_loop=args.open_loop)

    test = htf.Test(station_phases(limits), test_name="kmz52-calibration", test_description=__doc__.splitlines()[0],
                    part_number="KMZ52-compass-board", limits_version=limits.version)
    written: list[Any] = []
    test.add_output_callbacks(
        json_factory.OutputToJSON(str(records / "{dut_id}.{start_time_millis}.json"), indent=2),
        written.append,
    )
    server = _station_server(args.station_ui, records) if args.station_ui is not None else None
    if server is not None:
        test.add_output_callbacks(server.publish_final_state)
        server.start()
        print(f"OpenHTF station UI: http://127.0.0.1:{server.port}/", flush=True)
    codes = []
    try:
        for n in range(1, args.boards + 1):
            codes.append(_one_board(test, args, n, written, records))
    finally:
        if server is not None:
            server.stop()
    return max(codes, key=lambda c: (c != 0, c)) if codes else 7


def _one_board(test: Any, args: argparse.Namespace, n: int, written: list[Any], records: Path) -> int:
    """One board through the test: started by the operator's scan with --prompt (the identify phase holds the
    label against the board's own serial number); its record's outcome as an exit code."""
    from openhtf.plugs import user_input
    from openhtf.util import configuration

    configuration.CONF.load(compass_port=args.port.replace("{n}", str(n)))
    before = len(written)

    trigger = user_input.prompt_for_test_start(message=PROMPT, validator=str.strip) if args.prompt else None
    try:
        test.execute(test_start=trigger)
    except KeyboardInterrupt:  # Ctrl-C: OpenHTF aborted the test and wrote its record (ABORTED), then re-raised
        pass
    if len(written) == before:
        print("openhtf_station: the test ended without a record", file=sys.stderr)
        return 7
    record = written[-1]
    path = records / f"{record.dut_id}.{record.start_time_millis}.json"
    marginal = " (marginal)" if record.marginal else ""
    print(f"{record.outcome.name}{marginal} {record.dut_id}: {path}", flush=True)
    return EXIT_CODES.get(record.outcome.name, 7)


if __name__ == "__main__":
    sys.exit(main())
