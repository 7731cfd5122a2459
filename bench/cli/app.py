"""compass-bench: the command line, a thin layer over drivers/ and the bench procedures.

This module (app) builds the parser from the command modules and runs one command; every error ends in
one line on stderr and the exit code its class carries (README, "Exit codes"; context.exit_code_for).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

import bench.cli.helptext as helptext
from bench import __version__
from bench.cli.context import EXIT_INTERNAL, EXIT_OK, EXIT_USAGE, Parser, exit_code_for, offline_options
from bench.cli.suggest import MisplacedOption, options_before_command
from bench.common.signals import sigterm_as_interrupt
from drivers import DEFAULT_RESET_WAIT_S, DEFAULT_TIMEOUT_S, ExitCode


class _Deferred:
    """What a deferred builder call returned (an argument group, a subparsers action): calls on it wait too."""

    def __init__(self, owner: CommandParser) -> None:
        self._owner = owner

    def __getattr__(self, name: str) -> Callable[..., _Deferred]:
        return lambda *args, **kwargs: self._owner._defer(self, name, args, kwargs)


def _deferrable(name: str) -> Any:
    """A builder method of CommandParser: kept for later while the parser is not built, else argparse's own."""
    def call(self: CommandParser, *args: Any, **kwargs: Any) -> Any:
        if "_pending" in self.__dict__:
            return self._defer(self, name, args, kwargs)
        return getattr(Parser, name)(self, *args, **kwargs)
    call.__name__ = name
    return call


class CommandParser(Parser):
    """A command's parser whose arguments are added when it is first used (parsed, or anything of it read).

    The builder calls of a command module (add_argument, groups, set_defaults, nested commands) are kept, in
    order, and made on the real parser then: ``compass-bench info`` builds one command's arguments and
    ``--help`` none, instead of some two hundred arguments in twenty parsers (issue 28, start-up). Anything
    else, argparse's own attributes included, builds the parser first, so to every caller it is the parser.
    """

    def __init__(self, **kwargs: Any) -> None:
        self.__dict__["_pending"] = (kwargs, [])

    def _defer(self, target: object, name: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> _Deferred:
        result = _Deferred(self)
        self.__dict__["_pending"][1].append((target, name, args, kwargs, result))
        return result

    def _build(self) -> None:
        kwargs, calls = self.__dict__.pop("_pending")
        super().__init__(**kwargs)
        made: dict[int, Any] = {id(self): self}
        for target, name, args, call_kwargs, result in calls:
            made[id(result)] = getattr(made[id(target)], name)(*args, **call_kwargs)

    def __setattr__(self, name: str, value: Any) -> None:
        if "_pending" in self.__dict__:  # a description or epilog given before the parser is built
            self._defer(self, "__setattr__", (name, value), {})
        else:
            super().__setattr__(name, value)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or "_pending" not in self.__dict__:
            raise AttributeError(name)
        self._build()
        return getattr(self, name)

    add_argument = _deferrable("add_argument")
    add_argument_group = _deferrable("add_argument_group")
    add_mutually_exclusive_group = _deferrable("add_mutually_exclusive_group")
    add_subparsers = _deferrable("add_subparsers")
    set_defaults = _deferrable("set_defaults")
    configure = _deferrable("configure")


# each command module (its register(sub, common) adds its commands) with the commands it adds, in the order of
# --help; tests/bench/cli/test_launch.py holds the names against what each module adds
COMMAND_MODULES: dict[str, tuple[str, ...]] = {
    "bench.cli.board_cmds": ("info", "ports", "read", "heading", "characterise", "stream"),
    "bench.cli.cal_cmds": ("capture", "fit", "apply", "cal", "budget", "declination"),
    "bench.cli.chamber_cmds": ("chamber",),
    "bench.cli.station_cmds": ("calibrate", "verify", "results"),
    "bench.cli.web_cmds": ("station",),
    "bench.cli.mock_cmds": ("mock", "mock-control"),
    "bench.cli.conformance_cmds": ("conformance",),
}
_MODULE_OF = {command: module for module, commands in COMMAND_MODULES.items() for command in commands}


class TopParser(Parser):
    """compass-bench's own parser, which may hold one command module's commands alone (build_parser)."""

    def __init__(self, *, whole: bool, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.whole = whole

    def complete(self) -> argparse.ArgumentParser:
        """The parser with every command: itself, or the whole command line built now."""
        return self if self.whole else build_parser()


def _named_module(argv: Sequence[str], common: argparse.ArgumentParser) -> str | None:
    """The command module of the command ``argv`` names after common options alone (``--port mock:// info``);
    None for anything else (an option of a command given before it, no command, a mistyped one)."""
    takes_value = {option: action.nargs != 0 for action in common._actions for option in action.option_strings}
    i = 0
    while i < len(argv):
        token = argv[i]
        if token in _MODULE_OF:
            return _MODULE_OF[token]
        option = token.split("=", 1)[0]
        if option not in takes_value:
            return None
        i += 2 if takes_value[option] and "=" not in token else 1
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The whole command line: common options, then each command module's commands.

    Given the command line ``argv``, where it names a command after common options alone, only that command's
    module is loaded (`compass-bench --port mock:// info` loads no station, calibration or web code; issue 28,
    start-up); a message that needs the other commands (an option that belongs to one) builds them then
    (Parser.complete).
    """
    common = Parser(add_help=False, parents=[offline_options()])  # a board's commands: all of them
    common.add_argument("--port", default=argparse.SUPPRESS,
                        help="device path or pyserial URL (mock:// for the simulator); default $COMPASS_PORT")
    common.add_argument("--lg-env", default=argparse.SUPPRESS, metavar="FILE",
                        help="the board of a labgrid environment file's target main (its CompassBoardDriver; a "
                             "RemotePlace must be acquired), the same as --port labgrid:FILE; needs the labgrid extra")
    common.add_argument("--timeout", type=float, default=argparse.SUPPRESS,
                        help=f"reply deadline per command in seconds, before work time (default {DEFAULT_TIMEOUT_S:g})")
    common.add_argument("--reset-wait", type=float, default=argparse.SUPPRESS, metavar="S",
                        help="how long a booting or resetting board (a USB board re-enumerating) may stay silent "
                             f"(default {DEFAULT_RESET_WAIT_S:g})")

    named = None if argv is None else _named_module(argv, common)
    parser = TopParser(whole=named is None, prog="compass-bench",
                       description="Host tool for KMZ52 compass boards (AN00022).",
                       epilog="Each command's own page says what it does, with examples: compass-bench COMMAND "
                              "--help. The built-in simulated board is --port mock://.", parents=[common])
    parser.add_argument("--version", action="version", version=f"compass-bench {__version__}")
    # prog given: argparse would format the top level's usage to find it (a formatter sized to the terminal)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=CommandParser, prog=parser.prog)
    for module in COMMAND_MODULES if named is None else (named,):
        importlib.import_module(module).register(sub, common)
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


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; returns its exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    try:
        try:
            argv = options_before_command(parser, argv)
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
        with sigterm_as_interrupt():  # a service manager's stop ends a command as Ctrl-C does: locks released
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

