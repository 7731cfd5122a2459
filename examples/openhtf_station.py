"""An OpenHTF station that calibrates a KMZ52 compass board with kmz-compass-bench's procedure.

Written as an OpenHTF station is: a plug for the board (bench.integrations.openhtf_plug.CompassBoardPlug,
configured through OpenHTF's configuration), the station's steps as phases with measurements and
validators from the limits TOML, and OpenHTF's own JSON output callback writing one test record
per board. Needs the extra: pip install -e '.[openhtf]'.

    python examples/openhtf_station.py --port 'mock://?profile=typical&seed=3' --stage mock --records records/
    python examples/openhtf_station.py --port /dev/ttyUSB0 --stage grbl:/dev/ttyACM0 --records records/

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
    return p.parse_args(argv)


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
    try:
        test.execute()
    except KeyboardInterrupt:  # Ctrl-C: OpenHTF aborted the test and wrote its record (ABORTED), then re-raised
        pass
    if not written:
        print("openhtf_station: the test ended without a record", file=sys.stderr)
        return 7
    record = written[-1]
    path = records / f"{record.dut_id}.{record.start_time_millis}.json"
    marginal = " (marginal)" if record.marginal else ""
    print(f"{record.outcome.name}{marginal} {record.dut_id}: {path}")
    return EXIT_CODES.get(record.outcome.name, 7)


if __name__ == "__main__":
    sys.exit(main())
