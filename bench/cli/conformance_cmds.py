"""compass-bench conformance: check any board against PROTOCOL.md on the wire."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from bench.cli.context import EXIT_OK, UsageError, emit, open_from_args, port_of
from drivers.errors import ExitCode

EXIT_NONCONFORMING = ExitCode.FAIL


def _write_report(args: argparse.Namespace, results: list[Any], identity: dict[str, Any]) -> None:
    from bench.common.output import write_atomic
    from bench.reports.conformance_report import render
    command = "compass-bench conformance" + (" --destructive" if args.destructive else "") + \
        (" --sensor-model" if args.sensor_model else "")
    write_atomic(args.report, render([r.as_dict() for r in results], identity, port=str(port_of(args)),
                                     command=command), "--report")


def _timing(args: argparse.Namespace) -> Any:
    """PROTOCOL.md §6's answer-time tolerance from --time-scale and --answer-allowance-ms."""
    from bench.integrations.conformance import AnswerTiming
    if not 1.0 <= args.time_scale <= 1000.0:  # NaN fails both
        raise UsageError(f"--time-scale {args.time_scale}: must be 1 to 1000 (how many times slower than wall time "
                         f"the board's clock runs; 1 for a real board)")
    if args.answer_allowance_ms is None:
        return AnswerTiming(time_scale=args.time_scale)
    if not 0.0 <= args.answer_allowance_ms <= 10000.0:
        raise UsageError(f"--answer-allowance-ms {args.answer_allowance_ms}: must be 0 to 10000 ms")
    return AnswerTiming(time_scale=args.time_scale, allowance_s=args.answer_allowance_ms / 1000.0)


def cmd_conformance(args: argparse.Namespace) -> int:
    from bench.common.output import check_output
    from bench.integrations.conformance import run_conformance, table
    timing = _timing(args)
    if args.report:
        check_output(args.report, "--report")  # a bad path is said before the board is touched
    with open_from_args(args) as board:
        def note(result) -> None:
            if not args.json and sys.stderr.isatty():
                print(f"  {result.result:7s} {result.check}", file=sys.stderr)

        results = run_conformance(board, destructive=args.destructive, progress=note,
                                  sensor_model=args.sensor_model, timing=timing)
        identity = board.info.as_dict()
    if args.report:
        _write_report(args, results, identity)
    failed = [r for r in results if r.result == "FAIL"]
    if args.json:
        for r in results:
            print(json.dumps(r.as_dict()))
    else:
        emit(args, table(results), {})
    return EXIT_NONCONFORMING if failed else EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add the conformance command to the parser."""
    p = sub.add_parser("conformance", parents=[common],
                       help="check the board against PROTOCOL.md (read-only unless --destructive); exit 1 on a FAIL")
    p.add_argument("--destructive", action="store_true",
                   help="also the checks that write and erase the calibration storage and RESET the board (the "
                        "calibration it had is written back afterwards)")
    p.add_argument("--sensor-model", action="store_true",
                   help="the board runs PROTOCOL.md 9.3's conformance sensor model (the simulator's "
                        "profile=conformance, the C firmware's host builds): check reading values too")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                   help="the board's clock runs X times slower than wall time (an emulator on a loaded host): the "
                        "board's part of PROTOCOL.md 6's answer time, 20 ms plus the work, is allowed X times as long "
                        "(default 1, a real board)")
    p.add_argument("--answer-allowance-ms", type=float, default=None, metavar="MS",
                   help="what the link adds to a measured answer time (a USB serial adapter's latency timer, the "
                        "host's scheduler), allowed on top of PROTOCOL.md 6's bound (default 20)")
    p.add_argument("--report", metavar="FILE", default=None,
                   help="also write an HTML page of the run to FILE (board, every check with its PROTOCOL.md rule "
                        "ids and section, and a failure's bytes sent and received in hex), to attach to a ticket")
    p.set_defaults(func=cmd_conformance)
