"""compass-bench: the command line, a thin layer over drivers/ and the bench procedures.

This module (app) builds the parser from the command modules and runs one command; every error ends in
one line on stderr and the exit code its class carries (README, "Exit codes"; context.exit_code_for).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
from collections.abc import Callable, Iterator, Sequence

from bench import __version__
from bench.cli import helptext
from bench.cli.board_cmds import register as register_board_cmds
from bench.cli.cal_cmds import register as register_cal_cmds
from bench.cli.chamber_cmds import register as register_chamber_cmds
from bench.cli.conformance_cmds import register as register_conformance_cmds
from bench.cli.context import EXIT_INTERNAL, EXIT_OK, EXIT_USAGE, Parser, exit_code_for
from bench.cli.mock_cmds import register as register_mock_cmds
from bench.cli.station_cmds import register as register_station_cmds
from bench.cli.suggest import MisplacedOption, options_before_command
from bench.cli.web_cmds import register as register_web_cmds
from drivers import DEFAULT_RESET_WAIT_S, DEFAULT_TIMEOUT_S, ExitCode

# each command module adds its commands; the order is the order of --help
REGISTRARS = (register_board_cmds, register_cal_cmds, register_chamber_cmds, register_station_cmds, register_web_cmds,
              register_mock_cmds, register_conformance_cmds)


def build_parser() -> argparse.ArgumentParser:
    """The whole command line: common options, then each command module's commands."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--port", default=argparse.SUPPRESS,
                        help="device path or pyserial URL (mock:// for the simulator); default $COMPASS_PORT")
    common.add_argument("--lg-env", default=argparse.SUPPRESS, metavar="FILE",
                        help="the board of a labgrid environment file's target main (its CompassBoardDriver; a "
                             "RemotePlace must be acquired), the same as --port labgrid:FILE; needs the labgrid extra")
    common.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="machine-readable output")
    common.add_argument("--timeout", type=float, default=argparse.SUPPRESS,
                        help=f"reply deadline per command in seconds, before work time (default {DEFAULT_TIMEOUT_S:g})")
    common.add_argument("--reset-wait", type=float, default=argparse.SUPPRESS, metavar="S",
                        help="how long a booting or resetting board (a USB board re-enumerating) may stay silent "
                             f"(default {DEFAULT_RESET_WAIT_S:g})")

    parser = Parser(prog="compass-bench", description="Host tool for KMZ52 compass boards (AN00022).",
                    epilog="Each command's own page says what it does, with examples: compass-bench COMMAND --help. "
                           "The built-in simulated board is --port mock://.", parents=[common])
    parser.add_argument("--version", action="version", version=f"compass-bench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for register in REGISTRARS:
        register(sub, common)
    helptext.apply(sub)
    return parser


def _masked(text: str, args: argparse.Namespace) -> str:
    """A message with every secret the command's --db URL carries hidden, however a library quoted it (the
    last net under the results store's own redaction)."""
    url = getattr(args, "db", None)
    if not url:
        return text
    from bench.station.results import redact_text
    return redact_text(text, str(url))


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt while a command runs (the main thread only), so every context manager
    (the serial port's lock file, a board, a partial output) is left as after Ctrl-C, never abandoned."""
    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt
    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; returns its exit code."""
    parser = build_parser()
    try:
        try:
            argv = options_before_command(parser, sys.argv[1:] if argv is None else argv)
        except MisplacedOption as exc:
            parser.error(str(exc))
        args = parser.parse_args(argv)
        for name, default in (("port", None), ("json", False), ("timeout", DEFAULT_TIMEOUT_S),
                              ("reset_wait", DEFAULT_RESET_WAIT_S)):
            if not hasattr(args, name):
                setattr(args, name, default)
        if args.command is None:
            parser.print_help()
            return EXIT_USAGE
        if getattr(args, "lg_env", None):
            if args.port:
                parser.error("--lg-env FILE and --port PORT both name the board: give one")
            args.port = f"labgrid:{args.lg_env}"
        if not 0 < args.timeout < float("inf"):
            parser.error(f"--timeout {args.timeout}: must be a positive, finite number of seconds")
        if not 0 <= args.reset_wait < float("inf"):
            parser.error(f"--reset-wait {args.reset_wait}: must be 0 or more seconds")
    except SystemExit as exc:  # argparse's own exits (--help, --version, a usage error)
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        with _sigterm_as_interrupt():  # a service manager's stop ends a command as Ctrl-C does: locks released
            return func(args)
    except KeyboardInterrupt:
        print("\ncompass-bench: interrupted", file=sys.stderr)
        return ExitCode.ABORTED
    except BrokenPipeError:
        return EXIT_OK
    except Exception as exc:
        code = exit_code_for(exc)
        if code != EXIT_INTERNAL:  # an error this tool knows: one line, its own exit code
            print(f"compass-bench: error: {_masked(str(exc), args)}", file=sys.stderr)
            return code
        if os.environ.get("COMPASS_DEBUG"):  # a bug: say so in one line; COMPASS_DEBUG=1 shows the traceback
            raise
        print(f"compass-bench: internal error: {type(exc).__name__}: {_masked(str(exc), args)} (set "
              f"COMPASS_DEBUG=1 for the traceback and please report it)", file=sys.stderr)
        return EXIT_INTERNAL

