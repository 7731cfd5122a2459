"""compass-bench chamber: each compensation coil's own tempco from a chamber run (bench/station/chamber.py).

The chamber run from the arguments (``context.run_chamber``) is shared with ``cal coil-tempco`` and
``calibrate --chamber``; ``run_text`` says a run's result for a person.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from bench.cli.context import CHAMBER_HELP, EXIT_OK, check_chamber_spec, emit, open_from_args, open_stage, run_chamber
from drivers.errors import ExitCode


def run_text(board: Any, run: Any) -> str:
    """A chamber run for a person: per axis the tempco or why not, and how to use the figures."""
    temps = run.board_temperature_c or (float("nan"),)
    lines = [f"chamber run of {board.info.serial_number} in {run.chamber}: board at {min(temps):.1f}..{max(temps):.1f}"
             f" degC, {run.readings - run.readings_flagged} of {run.readings} readings kept"]
    for c in run.coils:
        at = f" at {c.heading_deg:g} deg" if c.heading_deg is not None else ""
        lines.append(f"{c.axis.name.lower()}: coil tempco {c.tempco_pct_per_k:+.6f} %/K ({c.field_a_per_m:.1f} A/m"
                     f"{at})" if c.tempco_pct_per_k is not None else
                     f"{c.axis.name.lower()}: not measured: {c.reason} "
                     f"(not stored: a record keeps its earlier figure, else the note's 0.01 %/K applies)")
    measured = run.measured()
    if len(measured) == len(run.coils):
        figures = ",".join(f"{c.tempco_pct_per_k:.6f}" for c in run.coils)
        lines.append(f"store them: compass-bench cal coil-tempco --coil-tempco {figures}")
    return "\n".join(lines)


def cmd_chamber(args: argparse.Namespace) -> int:
    """Run the chamber run and print each coil's tempco; nothing is written into the board."""
    from bench.cli.context import stage_options
    check_chamber_spec(args.chamber)
    options = stage_options(args)
    with open_from_args(args) as board:
        stage = open_stage(args.stage, board, **options) if args.stage else None
        try:
            run = run_chamber(board, args.chamber, stage, quiet=args.json)
        finally:
            if stage is not None:
                stage.close()
        data = {"port": board.port, "serial_number": board.info.serial_number, **run.as_dict()}
        text = run_text(board, run)
    emit(args, text, data)
    if not run.measured():
        print("compass-bench: error: the chamber run measured no coil: "
              + "; ".join(f"{c.axis.name.lower()}: {c.reason}" for c in run.coils), file=sys.stderr)
        return ExitCode.FAIL
    return EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("chamber", parents=[common],
                       help="chamber run: each compensation coil's own tempco, the board still from -40 to +85 degC "
                            "(prints them; cal coil-tempco stores them)")
    p.add_argument("--chamber", required=True, metavar="SPEC", help=CHAMBER_HELP)
    p.add_argument("--stage", help="the turntable (mock, manual or grbl:PORT): the board is held at 45 and 225 deg so "
                                   "that hard iron cannot cancel an axis's field at both; without, as it stands")
    from bench.cli.context import stage_flags
    stage_flags(p)
    p.set_defaults(func=cmd_chamber)
