"""'Did you mean' for the command line: commands, options, URL schemes and stage names, by difflib's
closeness; and a command's option given before the command name, put where it belongs.

    compass-bench headng                 -> invalid choice: 'headng' (did you mean heading?)
    compass-bench heading --cont 3       -> unrecognized argument --cont (did you mean --count?)
    compass-bench --port mokc:// info    -> unknown scheme 'mokc://' (did you mean mock://?)
    compass-bench --stage mock capture   -> the same as compass-bench capture --stage mock
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Iterable, Sequence

# port schemes the drivers open themselves, beside pyserial's URL handlers (protocol_*.py modules)
DRIVER_SCHEMES = ("i2c-tcp", "mock-i2c")


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """' (did you mean X?)' for the closest of ``choices``, or '' when none is close."""
    import difflib  # for a mistake only: a right command line never loads it

    found = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {found[0]}?)" if found else ""


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The parser's commands by name (argparse has no public accessor for them)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def option_strings(parser: argparse.ArgumentParser) -> list[str]:
    return [o for action in parser._actions for o in action.option_strings]


def _takes_value(parser: argparse.ArgumentParser, option: str) -> bool:
    for action in parser._actions:
        if option in action.option_strings:
            return action.nargs != 0
    return False


def _command_parser(parser: argparse.ArgumentParser, argv: Sequence[str]) -> tuple[list[str], argparse.ArgumentParser]:
    """The command path in ``argv`` (e.g. ['station', 'serve']) and the parser that reads its options."""
    path: list[str] = []
    current = parser
    for token in argv:
        commands = subcommands(current)
        if token in commands:
            path.append(token)
            current = commands[token]
        elif not commands:
            break
    return path, current


def unrecognized(parser: argparse.ArgumentParser, argv: Sequence[str],
                 extras: Sequence[str]) -> tuple[argparse.ArgumentParser, str]:
    """argparse's 'unrecognized arguments', made to teach: the parser of the command they were given to, and
    each unknown option with the commands it belongs to, or else the closest option of that command."""
    path, command = _command_parser(parser, argv)
    where = " ".join(path) or "compass-bench"
    parts = []
    for token in extras:
        if not token.startswith("-"):
            continue
        option = token.split("=", 1)[0]
        owners = [name for name, sub in subcommands(parser).items() if option in option_strings(sub)]
        hint = f" (an option of {', '.join(owners)}, not of {where})" if owners else \
            did_you_mean(option, option_strings(command))
        parts.append(f"{option}{hint}")
    if not parts:
        return command, f"unrecognized arguments: {' '.join(extras)}"
    return command, f"unrecognized option{'s' if len(parts) > 1 else ''}: {'; '.join(parts)}"


def invalid_choice(message: str) -> str:
    """argparse's 'invalid choice: X (choose from ...)' with the closest choice named first."""
    match = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)$", message)
    if not match:
        return message
    choices = re.findall(r"'([^']*)'", match.group(2))
    hint = did_you_mean(match.group(1), choices)
    return message[:match.start()] + f"invalid choice: '{match.group(1)}'{hint} (choose from " \
        f"{', '.join(choices)})" if hint else message


class MisplacedOption(Exception):
    """An option given before a command name that does not take it."""


def options_before_command(parser: argparse.ArgumentParser, argv: Sequence[str]) -> list[str]:
    """``argv`` with a command's options given before the command name moved after it, where they belong
    (``--stage mock capture --csv x.csv`` -> ``capture --stage mock --csv x.csv``); MisplacedOption names the
    commands an option belongs to when the command given does not take it."""
    commands = subcommands(parser)
    shared = set(option_strings(parser))  # the top level's own: --port, --json, ..., --help, --version
    argv = list(argv)
    moved: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        if token in commands or token == "--":
            path, command = _command_parser(parser, argv[i:])
            for option in (t.split("=", 1)[0] for t in moved if t.startswith("-")):
                if option not in option_strings(command):
                    owners = [name for name, sub in commands.items() if option in option_strings(sub)]
                    raise MisplacedOption(f"{option} is an option of {', '.join(owners)}, not of {' '.join(path)}"
                                          f"{did_you_mean(option, option_strings(command))}")
            end = i + len(path)
            return argv[:end] + moved + argv[end:]
        option = token.split("=", 1)[0]
        if not token.startswith("-") or option in shared:
            i += 1 + (option in shared and "=" not in token and _takes_value(parser, option))
            continue
        holders = [sub for sub in commands.values() if option in option_strings(sub)]
        if not holders:
            i += 1
            continue
        width = 1 + ("=" not in token and _takes_value(holders[0], option) and i + 1 < len(argv))
        moved += argv[i:i + width]
        del argv[i:i + width]
    return argv + moved


def known_schemes() -> list[str]:
    """The URL schemes a port string may have here: pyserial's handlers (the simulator's included, once
    registered), the ones the drivers open themselves and plugins' (bench.station.registry)."""
    import pkgutil  # for a mistyped scheme only

    import serial

    from bench.station.registry import Kind
    from bench.station.registry import schemes as registered

    schemes = set(DRIVER_SCHEMES) | {n for n, s in registered(Kind.PORT).items() if s.origin != "built in"}
    for package in serial.protocol_handler_packages:
        try:
            module = __import__(package, fromlist=["__path__"])
        except ImportError:
            continue
        for info in pkgutil.iter_modules(getattr(module, "__path__", [])):
            if info.name.startswith("protocol_"):
                schemes.add(info.name[len("protocol_"):])
    return sorted(schemes)


def _opens_without_plugins(scheme: str) -> bool:
    """A built-in scheme, one the drivers open or one of pyserial's handlers (the simulator's included)."""
    import importlib.util

    import serial

    from bench.station.registry import BUILT_IN, Kind

    if scheme in DRIVER_SCHEMES or any(s.kind is Kind.PORT and s.name == scheme for s in BUILT_IN):
        return True
    if not scheme.replace("-", "_").isidentifier():
        return False
    for package in serial.protocol_handler_packages:
        try:
            if importlib.util.find_spec(f"{package}.protocol_{scheme}") is not None:
                return True
        except ImportError:
            continue
    return False


def unknown_scheme(port: str) -> str:
    """Why a port string's URL scheme cannot be opened here, with the closest known one; '' when it can."""
    if "://" not in port:
        return ""
    scheme = port.split("://", 1)[0].lower()
    if _opens_without_plugins(scheme):  # the usual case, without reading every installed package's entry points
        return ""
    schemes = known_schemes()
    if scheme in schemes:
        return ""
    hint = did_you_mean(scheme, schemes)
    hint = f" (did you mean {hint[15:-2]}://?)" if hint else ""
    return (f"unknown scheme '{scheme}://'{hint}; port strings here are a device path, "
            f"{', '.join(s + '://' for s in schemes)}, i2c:BUS:ADDR or labgrid:FILE")
