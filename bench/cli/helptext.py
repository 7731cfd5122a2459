"""What each command's own --help page says before its flags: a paragraph on what the command does and
when to use it, and examples that run as written on the simulated board (tests/bench/cli/test_help.py
parses every one). The one-line summaries of `compass-bench --help` stay where each command is added.
"""

from __future__ import annotations

import argparse
import functools
import textwrap
from dataclasses import dataclass


@dataclass(frozen=True)
class CommandHelp:
    """A command's paragraph and its example command lines (without the leading 'compass-bench')."""

    paragraph: str
    examples: tuple[str, ...]


HELP: dict[str, CommandHelp] = {
    "info": CommandHelp(
        "Identify the board: protocol and firmware version, serial number, boot counter, the axes fitted and the "
        "front end's figures. The first thing to run on a new board or a new port.",
        ("info --port mock://", "info --port /dev/ttyUSB0 --json")),
    "ports": CommandHelp(
        "List the serial ports of this machine with their USB identity (VID:PID, serial number, manufacturer, "
        "product, location) and, for each, a hwgrep:// port string that finds the same board again after it moved "
        "from /dev/ttyUSB0 to /dev/ttyUSB1.",
        ("ports", "ports --json")),
    "read": CommandHelp(
        "Read the raw bridge levels of every axis in both flip polarities, the offset-free signal (Vp - Vn)/2 and "
        "the offset (Vp + Vn)/2 (note eq. 4 and 5), and the field: through the feedback loop where the board has "
        "compensation coils, else from the sensor's nominal sensitivity.",
        ("read --port mock://", "read --port 'mock://?profile=worst' --no-flip --json")),
    "heading": CommandHelp(
        "Print the live heading, offset cancelled by flipping, tilt-compensated on a board with a z axis and an "
        "accelerometer, through the board's stored calibration (or --cal FILE, or --raw for none). Runs until "
        "Ctrl-C; --count N prints N readings and stops.",
        ("heading --port 'mock://?profile=ideal&heading_deg=42' --count 3",
         "heading --port /dev/ttyUSB0 --cal board-cal.json")),
    "characterise": CommandHelp(
        "Measure a board against the KMZ52's specification (offset, sensitivity by coil sweeps, noise, flip "
        "effectiveness, temperature coefficients, beta and delta-S with a stage) and write a report with every "
        "figure and its raw data into --out DIR.",
        ("characterise --port 'mock://?profile=typical' --stage mock --out char-report",)),
    "stream": CommandHelp(
        "Record the board's sample stream at wire speed for --seconds S: raw levels and fields written to --csv "
        "as they arrive, with the samples received, the samples lost (held against the board's own drop count) and "
        "the rate achieved. Ctrl-C keeps what was recorded.",
        ("stream --port mock:// --seconds 2 --csv stream.csv",)),
    "capture": CommandHelp(
        "Capture a rotation for a calibration: turntable steps at known angles (--stage), or turned by hand "
        "(--free) with live sector coverage, into a CSV file that 'fit' reads, and the Lissajous test diagram "
        "(note Figure 20) as PNG. --live shows it in the browser as it happens.",
        ("capture --port 'mock://?profile=typical' --stage mock --csv turn.csv",
         "capture --port 'mock://?profile=typical' --stage mock --free --csv hand.csv")),
    "fit": CommandHelp(
        "Fit a calibration to a capture file from anywhere (this tool's capture, a CSV of another logger): the "
        "columns pick the model, outliers and flagged rows are left out and listed, and a capture that cannot be "
        "fitted is refused naming its cause. --out writes the calibration JSON for 'cal write' and 'apply'.",
        ("fit turn.csv --out board-cal.json", "fit turn.csv --json")),
    "apply": CommandHelp(
        "Print the heading of every row of a capture file under a calibration JSON, tilt-compensated where the "
        "file has z and pitch/roll, and the true heading with a declination (given, or from WMM2025 for "
        "--lat/--lon).",
        ("apply turn.csv --cal board-cal.json --json",
         "apply turn.csv --cal board-cal.json --lat 52.0 --lon 4.4 --json")),
    "cal": CommandHelp(
        "The calibration stored in the board: show it, write a calibration JSON into it (atomically, into the "
        "other of two slots, read back and compared), erase it, or add each compensation coil's measured tempco "
        "to it (coil-tempco).",
        ("cal show --port 'mock://?nvm_file=board.nvm'", "cal write board-cal.json --port /dev/ttyUSB0")),
    "budget": CommandHelp(
        "The compass's system error budget (note Table 2): each error term computed exactly over the full circle "
        "from the figures given, and the total by eq. 16. Needs no board.",
        ("budget --offset-pct 1 --ds-pct 2 --beta-deg 0.5 --json",)),
    "declination": CommandHelp(
        "Declination and inclination at a place and date from the World Magnetic Model WMM2025 (no network "
        "needed), with a warning in the blackout and caution zones near the magnetic poles.",
        ("declination --lat 52.0 --lon 4.4 --json", "declination --lat 60 --lon -45 --date 2026-06-01")),
    "chamber": CommandHelp(
        "A chamber run: the board held still while a climatic chamber steps from -40 to +85 degC, and each "
        "compensation coil's own field-factor tempco measured against the earth's field, which does not drift. "
        "Prints them and writes nothing; 'cal coil-tempco' stores them.",
        ("chamber --port 'mock://?profile=typical' --chamber mock --stage mock",)),
    "calibrate": CommandHelp(
        "The production station's procedure for each board: identify, self-test, offset by flipping, turntable "
        "capture, fit, calibration written and read back, verification at 8 reference angles, PASS/FAIL against "
        "the limits, recorded in the results database and reported. Several fixtures run at once with --fixture "
        "or --station FILE.",
        ("calibrate --port 'mock://?profile=typical' --stage mock",
         "calibrate --station examples/line-1.toml --boards 2")),
    "verify": CommandHelp(
        "The station's verification step alone, on a board calibrated before: the heading error at 8 reference "
        "angles on the stage, judged against the limits.",
        ("verify --port 'mock://?profile=typical&nvm_file=board.nvm' --stage mock",)),
    "results": CommandHelp(
        "List the station's recorded runs (filter by board, verdict or station; --limit N the latest N, newest "
        "first), the yield and each measurement's distribution with Cpk; export them as CSV, write the station "
        "summary report or the per-board reports.",
        ("results", "results --verdict FAIL --limit 10", "results --report station-summary.html")),
    "station": CommandHelp(
        "The production line in the browser: 'station serve' shows every fixture with its serial field, live "
        "progress and verdict, and the history's yield and control charts; operators start and watch boards from "
        "a tablet or a desktop.",
        ("station serve --station examples/line-1.toml",)),
    "station serve": CommandHelp(
        "Serve the station page: each fixture with its serial field (a barcode scanner types into it), live step "
        "and progress, the Lissajous filling in, a large verdict with the failed limits in words; the history's "
        "yield, Pareto, histograms and control charts. Loopback by default; any other bind needs a token. Ctrl-C "
        "stops taking boards, lets running ones stop at their next step and records them, then exits.",
        ("station serve --station examples/line-1.toml",
         "station serve --fixture 'mock://?profile=typical&seed={n}=mock' --bind 127.0.0.1:8080")),
    "mock": CommandHelp(
        "Serve a simulated board as a separate process: on a pseudo-terminal (--pty, prints /dev/pts/N) or on "
        "loopback TCP (--tcp), with a control endpoint to turn it, warm it or cut its power while a command runs "
        "against it; --describe prints a simulated board's true parameters, --keys every simulator key.",
        ("mock --pty 'mock://?profile=typical'", "mock --describe 'mock://?profile=worst&seed=3' --json",
         "mock --keys")),
    "mock-control": CommandHelp(
        "Send control lines to a running simulator (the 'control: HOST:PORT' line that 'mock' prints): set its "
        "heading or tilt, power it off and on, drive its simulated GRBL (PROTOCOL.md section 8).",
        ("mock-control 127.0.0.1:40123 set heading_deg 135", "mock-control 127.0.0.1:40123 power cycle")),
    "conformance": CommandHelp(
        "Check a board's firmware against PROTOCOL.md: framing, every command, errors and limits; read-only unless "
        "--destructive (which writes and erases calibration slots). Exit 1 on a FAIL.",
        ("conformance --port 'mock://?profile=conformance'", "conformance --port /dev/ttyUSB0 --json")),
}


def _page(entry: CommandHelp) -> tuple[str, str]:
    paragraph = textwrap.fill(entry.paragraph, width=100)
    examples = "\n".join(f"  compass-bench {line}" for line in entry.examples)
    return paragraph, f"example{'s' if len(entry.examples) > 1 else ''}:\n{examples}"


def _describe(entry: CommandHelp, parser: argparse.ArgumentParser) -> None:
    parser.description, parser.epilog = _page(entry)
    parser.formatter_class = argparse.RawDescriptionHelpFormatter


# the commands with actions of their own (station serve), as the prefix of their actions' names
_NESTED = {key.rsplit(" ", 1)[0] + " " for key in HELP if " " in key}


def apply(sub: argparse._SubParsersAction, prefix: str = "") -> None:
    """Give each command of ``sub`` (and of its own actions, as station serve) its paragraph and examples.

    The page is written when the command's parser is built (Parser.configure; bench.cli.app builds only the
    command used), not for every command at each start (issue 28, start-up)."""
    for name, parser in sub.choices.items():
        entry = HELP.get(f"{prefix}{name}")
        if entry is not None:
            parser.configure(functools.partial(_describe, entry))
        nested = f"{prefix}{name} "
        if nested in _NESTED:  # the others' arguments are not built for this (bench.cli.app)
            for action in parser._actions:
                if isinstance(action, argparse._SubParsersAction):
                    apply(action, nested)
