"""compass-bench mock: serve a simulated board on a pty or TCP port, or describe one."""

from __future__ import annotations

import argparse
import sys
from typing import Any, cast

from bench.cli.context import EXIT_DEVICE, EXIT_LINK, EXIT_OK, EXIT_TIMEOUT, UsageError, emit, offline_options


def _print_keys(args: argparse.Namespace) -> int:
    """Every simulator key, its type, default and meaning; with --json one object (a NaN default, drawn per
    board from the seed, is null there)."""
    import math

    from mocks.config import KEYS
    human = "\n".join(f"{spec.name:36s} {spec.kind.__name__:6s} {spec.default!s:10s} {spec.doc}" for spec in KEYS)
    keys = [{"name": spec.name, "type": spec.kind.__name__, "doc": spec.doc,
             "default": None if isinstance(spec.default, float) and math.isnan(spec.default) else spec.default}
            for spec in KEYS]
    emit(args, human, {"keys": keys})
    return EXIT_OK


def _mock_config(args: argparse.Namespace) -> tuple[str, Any]:
    """The port string the command names (with --line-baud folded in) and its configuration."""
    from mocks.config import MockConfigError, parse_mock_url
    url = args.describe or args.mockport or "mock://"
    if args.line_baud is not None:
        url += ("&" if "?" in url else "?") + f"line_baud={args.line_baud}"
    try:
        if url.lower().startswith("mock-i2c://"):  # the same board as an I2C target: describe it too
            return url, parse_mock_url(url, scheme="mock-i2c", allow_netloc=True)[1]
        return url, parse_mock_url(url)[1]
    except MockConfigError as exc:
        raise UsageError(str(exc)) from None


def _describe(args: argparse.Namespace, config: Any) -> int:
    from mocks.physics import draw_parameters
    params = draw_parameters(config)
    truth = {**params.characterisation_keys(config["preamp_gain"]), "parameters": params.as_dict()}
    emit(args, "\n".join(f"{k:44s} {v}" for k, v in truth.items() if k != "parameters"), truth)
    return EXIT_OK


def _grbl_flags_given(args: argparse.Namespace) -> bool:
    return bool(args.grbl_fast or args.grbl_axes != 3 or args.grbl_speed is not None or args.grbl_accel is not None
                or args.grbl_setting or args.grbl_reset_on_open)


def _check_serve_flags(args: argparse.Namespace, url: str) -> None:
    """One way to serve, GRBL flags only with --grbl on a pty, and a serial port string."""
    if bool(args.pty) == bool(args.tcp):
        raise UsageError("mock: give exactly one of --pty, --tcp HOST:PORT, --describe MOCKPORT, --keys")
    if _grbl_flags_given(args) and not args.grbl:
        raise UsageError("mock --grbl-* flags shape the simulated GRBL turntable: add --grbl (or use --grbl-for)")
    if args.grbl and not args.pty:
        raise UsageError("mock --grbl serves the simulated turntable on a second pty: use it with --pty")
    if url.lower().startswith("mock-i2c://"):
        raise UsageError("mock --pty/--tcp serve the serial protocol: give a mock:// port string")


def _serve_tcp(board: Any, spec: str) -> int:
    from mocks import server
    host, sep, port_text = spec.rpartition(":")
    if not sep or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise UsageError(f"--tcp {spec!r}: expected HOST:PORT, e.g. 127.0.0.1:0 (0 picks a free port)")
    try:
        server.serve_tcp(board, host, int(port_text))  # checks the resolved address is loopback
    except ValueError as exc:
        raise UsageError(f"--tcp {exc}") from None
    except OSError as exc:
        raise UsageError(f"--tcp {spec!r}: cannot listen: {exc.strerror or exc}") from None
    return EXIT_OK


def _serve_grbl_for(args: argparse.Namespace) -> int:
    """A simulated GRBL on a pty of its own, turning the board behind another simulator's control endpoint."""
    from mocks import server
    from mocks.remote_turntable import RemoteBoard, RemoteBoardError
    others = [flag for flag, given in (("--pty", args.pty), ("--tcp", args.tcp), ("--describe", args.describe),
                                       ("--grbl", args.grbl), ("MOCKPORT", args.mockport)) if given]
    if others:
        raise UsageError(f"mock --grbl-for serves only a turntable for a simulator that runs already: drop "
                         f"{', '.join(others)}")
    try:
        remote = RemoteBoard(args.grbl_for)
        grbl = _grbl_simulator(cast(Any, remote), args, mount_deg=remote.heading_deg())  # the table stays put
        server.serve_grbl_for(grbl, remote)
    except ValueError as exc:
        raise UsageError(f"--grbl-for {exc}") from None
    except RemoteBoardError as exc:
        print(f"compass-bench: error: mock --grbl-for: {exc}", file=sys.stderr)
        return EXIT_LINK
    return EXIT_OK


def cmd_mock(args: argparse.Namespace) -> int:
    """Serve a simulated board on a pty or loopback TCP, describe one, or list the simulator's keys."""
    from mocks.firmware import SimulatedBoard

    if args.keys:
        return _print_keys(args)
    if args.grbl_for:
        return _serve_grbl_for(args)
    url, config = _mock_config(args)
    if args.describe:
        return _describe(args, config)
    _check_serve_flags(args, url)
    if config["simulated_time"]:
        raise UsageError("mock --pty/--tcp serve in real time (the host is another process): drop simulated_time")
    try:
        board = SimulatedBoard(config)
    except ValueError as exc:  # e.g. an nvm_file that is not an NVM image
        raise UsageError(f"{url}: {exc}") from None
    if args.tcp:
        return _serve_tcp(board, args.tcp)
    from mocks import server
    server.serve_pty(board, grbl=_grbl_simulator(board, args) if args.grbl else None)
    return EXIT_OK


CONTROL_TIMEOUT_S = 10.0


def _control_failure(address: str, text: str, code: int) -> int:
    print(f"compass-bench: error: mock-control {address}: {text}", file=sys.stderr)
    return code


def cmd_mock_control(args: argparse.Namespace) -> int:
    """Send control lines to a simulator's control endpoint and print each answer."""
    import socket

    host, sep, port_text = args.address.rpartition(":")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) <= 65535:
        raise UsageError(f"mock-control {args.address!r}: expected HOST:PORT, the 'control:' line of "
                         f"compass-bench mock")
    lines = [part.strip() for part in " ".join(args.words).split(";") if part.strip()]
    if not lines:
        raise UsageError("mock-control: give a command, e.g. 'set heading_deg 135' or 'help'")
    try:
        sock = socket.create_connection((host.strip("[]"), int(port_text)), timeout=CONTROL_TIMEOUT_S)
    except TimeoutError:
        return _control_failure(args.address, f"no answer within {CONTROL_TIMEOUT_S:g} s", EXIT_TIMEOUT)
    except OSError as exc:
        return _control_failure(args.address, f"cannot connect: {exc.strerror or exc}", EXIT_LINK)
    failed = False
    with sock:
        reader = sock.makefile("rb")
        for line in lines:
            try:
                sock.sendall(line.encode("utf-8") + b"\n")
                answer = reader.readline().decode("utf-8", "replace").strip()
            except TimeoutError:
                return _control_failure(args.address, f"no answer within {CONTROL_TIMEOUT_S:g} s", EXIT_TIMEOUT)
            except OSError as exc:
                return _control_failure(args.address, str(exc.strerror or exc), EXIT_LINK)
            if not answer:
                return _control_failure(args.address, "the endpoint closed the connection", EXIT_LINK)
            print(answer, flush=True)
            failed = failed or not answer.startswith("ok")
    return EXIT_DEVICE if failed else EXIT_OK


def _grbl_setting(text: str, known: dict[int, float]) -> tuple[int, float]:
    """--grbl-setting $N=VALUE as (N, VALUE); a usage error unless N is a GRBL setting and VALUE 0 or more."""
    key_text, sep, value_text = text.lstrip("$").partition("=")
    try:
        key, value = int(key_text), float(value_text)
    except ValueError:
        key, value = -1, 0.0
    if not sep or (key not in known and not 100 <= key <= 133) or not value >= 0:
        raise UsageError(f"--grbl-setting {text!r}: expected $N=VALUE with a GRBL setting number, e.g. $110=500")
    return key, value


def _grbl_simulator(board: Any, args: argparse.Namespace, mount_deg: float = 0.0) -> Any:
    """GRBL 1.1h as it ships ($110=500, $120=10, 3 axes), then --grbl-fast, speed/accel, --grbl-setting."""
    from mocks.grbl import DEFAULT_SETTINGS, FAST_TABLE, GrblSimulator
    settings: dict[int, float] = dict(FAST_TABLE) if args.grbl_fast else {}
    for name, value, key, scale in (("--grbl-speed", args.grbl_speed, 110, 60.0),
                                    ("--grbl-accel", args.grbl_accel, 120, 1.0)):
        if value is not None:
            if not (value > 0 and value < 1e7):
                raise UsageError(f"{name} {value}: must be a positive number")
            settings[key] = value * scale
    for text in args.grbl_setting or []:
        key, value = _grbl_setting(text, DEFAULT_SETTINGS)
        settings[key] = value
    return GrblSimulator(board, axes=args.grbl_axes, settings=settings, reset_on_open=args.grbl_reset_on_open,
                         mount_deg=mount_deg)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add this module's commands to the parser."""
    p = sub.add_parser("mock", parents=[common], help="serve a simulated board on a pty or TCP port")
    p.add_argument("mockport", nargs="?", help="mock://?key=value&... choosing the simulated board")
    p.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal")
    p.add_argument("--tcp", metavar="HOST:PORT", help="serve on loopback TCP (port 0: a free one)")
    p.add_argument("--describe", metavar="MOCKPORT", help="print the true parameters of that simulated board")
    p.add_argument("--keys", action="store_true", help="list every simulator key with its default")
    p.add_argument("--line-baud", type=int, help="pace the board's output as a UART at this baud rate (8N1)")
    p.add_argument("--grbl", action="store_true", help="with --pty: also a GRBL turntable turning this board")
    p.add_argument("--grbl-for", metavar="HOST:PORT",
                   help="serve only a simulated GRBL turntable, on a pty of its own (its path the first line), "
                        "turning the board of the simulator whose control endpoint this is (the 'control:' line of "
                        "compass-bench mock --pty or of kmz_simavr); the --grbl-* flags shape it")
    p.add_argument("--grbl-axes", type=int, choices=(3, 4), default=3,
                   help="3 (stock GRBL 1.1h, the default) or 4 (a grblHAL-like controller with an A axis)")
    p.add_argument("--grbl-fast", action="store_true",
                   help="a fast table for CI: $110=5400 deg/min (90 deg/s), $120=180 deg/s^2 (default: GRBL's own "
                        "$110=500, $120=10)")
    p.add_argument("--grbl-speed", type=float, help="turntable max rate, deg/s (sets $110 = 60 x this)")
    p.add_argument("--grbl-accel", type=float, help="turntable acceleration, deg/s^2 (sets $120)")
    p.add_argument("--grbl-setting", action="append", metavar="$N=VALUE",
                   help="any GRBL setting, as stored in its EEPROM, e.g. $10=0 or $100=8.889; repeat for several")
    p.add_argument("--grbl-reset-on-open", action="store_true",
                   help="an Arduino that resets (1 s in its bootloader) each time the port is opened")
    p.set_defaults(func=cmd_mock)

    p = sub.add_parser("mock-control", parents=[offline_options()], help="send control lines to a running simulator")
    p.add_argument("address", metavar="HOST:PORT", help="the 'control:' address that compass-bench mock printed")
    p.add_argument("words", nargs="+", metavar="CMD",
                   help="a control line, e.g. set heading_deg 135 (';' separates several); 'help' lists them")
    p.set_defaults(func=cmd_mock_control)
