"""compass-bench: the command line, a thin layer over drivers/ and the bench procedures.

Every user mistake ends in one line on stderr and a non-zero exit code (README, "Exit
codes"); a traceback means a bug in this tool.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Callable, NoReturn, Sequence

from drivers import (CompassBoard, CompassError, CompassTimeoutError, DeviceError, LinkError, PortSpecError,
                     ProtocolError, open_board)
from firmware_protocol.messages import Axis

import numpy as np

from . import __version__
from .conditioning import bridge_to_field_a_per_m, flip_signal

EXIT_OK = 0
EXIT_USAGE = 2  # bad arguments, port string, profile or file
EXIT_LINK = 3  # the port cannot be opened or failed
EXIT_TIMEOUT = 4  # nothing answered in time
EXIT_PROTOCOL = 5  # something answered, but not the protocol
EXIT_DEVICE = 6  # the board answered with an error
EXIT_INTERNAL = 70

MOCK_HINT = "the built-in simulated board is --port mock:// (e.g. 'mock://?profile=typical&seed=1')"


class UsageError(Exception):
    """A mistake in what the user asked for; exits with EXIT_USAGE."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _emit(args: argparse.Namespace, human: str, data: dict[str, Any]) -> None:
    if args.json:
        print(json.dumps(data, allow_nan=False))
    else:
        print(human)


def _available_ports() -> str:
    try:
        from serial.tools import list_ports
        ports = [f"{p.device} ({p.description})" if p.description and p.description != "n/a" else p.device
                 for p in list_ports.comports()]
    except Exception:  # listing is a courtesy; never fail because of it
        ports = []
    return ", ".join(ports) if ports else "none found"


def _port(args: argparse.Namespace) -> str:
    port = args.port or os.environ.get("COMPASS_PORT", "")
    if not port:
        raise UsageError(f"no port given: use --port PORT or set COMPASS_PORT; serial ports here: "
                         f"{_available_ports()}; {MOCK_HINT}")
    return port


def _open(args: argparse.Namespace) -> CompassBoard:
    return open_port(_port(args), timeout_s=args.timeout)


def open_port(port: str, **kwargs: Any) -> CompassBoard:
    """Any port string the tool accepts, the simulator's included (mock://, mock-i2c://)."""
    import mocks  # the mock:// URL handler; the simulator itself loads only when such a port is opened
    mocks.register()
    try:
        if port.lower().startswith("mock-i2c:"):
            from mocks.i2c import bus_for_url
            bus, _ = bus_for_url(port, clock=kwargs.get("clock"))
            return open_board(port, i2c_bus=bus, **kwargs)
        return open_board(port, **kwargs)
    except ValueError as exc:  # a mock:// string the simulator refused
        raise PortSpecError(str(exc), port=port) from None


# --- commands ---------------------------------------------------------------------------------

def cmd_info(args: argparse.Namespace) -> int:
    with _open(args) as board:
        info = board.info.as_dict()
        info["port"] = board.port
    lines = [f"{k:34s} {v}" for k, v in info.items()]
    _emit(args, "\n".join(lines), info)
    return EXIT_OK


def _axis_name(axis: Axis) -> str:
    return axis.name.lower()


def cmd_read(args: argparse.Namespace) -> int:
    if args.averaging < 1:
        raise UsageError(f"--averaging {args.averaging}: must be 1 or more")
    with _open(args) as board:
        info = board.info
        if args.averaging > info.max_averaging:
            raise UsageError(f"--averaging {args.averaging}: this board averages at most {info.max_averaging}")
        temperature = board.read_temperature_c()
        accel = board.read_accel().as_tuple() if info.accelerometer else None
        axes: dict[str, dict[str, float]] = {}
        if args.no_flip:
            raw = board.read_raw(averaging=args.averaging)
            clipped = raw.clipped
            for axis, code in zip(raw.axes, raw.level_code):
                level = info.code_to_bridge_mv_per_v(code)
                axes[_axis_name(axis)] = {"level_code": code, "level_mv_per_v": level,
                                          "field_a_per_m": float(bridge_to_field_a_per_m(level))}
        else:
            flipped = board.read_flipped(averaging=args.averaging)
            clipped = flipped.clipped
            signal, offset = flip_signal(flipped.set_code, flipped.reset_code)
            for i, axis in enumerate(flipped.axes):
                signal_mv = info.code_to_bridge_mv_per_v(float(signal[i]))
                axes[_axis_name(axis)] = {
                    "set_code": flipped.set_code[i], "reset_code": flipped.reset_code[i],
                    "signal_code": float(signal[i]), "offset_code": float(offset[i]),
                    "signal_mv_per_v": signal_mv,
                    "offset_mv_per_v": info.code_to_bridge_mv_per_v(float(offset[i])),
                    "field_a_per_m": float(bridge_to_field_a_per_m(signal_mv)),
                }
    data: dict[str, Any] = {
        "port": board.port, "serial_number": info.serial_number, "flip": not args.no_flip,
        "averaging": args.averaging, "temperature_c": temperature, "axes": axes,
        "clipped": [_axis_name(a) for a in clipped],
        "field_note": "field_a_per_m uses the KMZ52's nominal 16 (mV/V)/(kA/m) and the board's nominal gain",
    }
    if accel is not None:
        data["accel_g"] = list(accel)
    mode = "single polarity, offset NOT cancelled" if args.no_flip else "offset cancelled by flipping"
    lines = [f"board {info.serial_number} on {board.port}: {mode}, averaging {args.averaging}, "
             f"{temperature:.2f} degC"]
    keys = list(next(iter(axes.values())).keys())
    lines.append("axis " + " ".join(f"{k:>16s}" for k in keys))
    for name, values in axes.items():
        lines.append(f"{name:4s} " + " ".join(f"{values[k]:16.4f}" for k in keys))
    if accel is not None:
        lines.append("accel_g " + " ".join(f"{v:+.4f}" for v in accel))
    if clipped:
        lines.append("WARNING: ADC clipped on " + ",".join(data["clipped"]) + ": those values are not valid")
    _emit(args, "\n".join(lines), data)
    return EXIT_OK


def cmd_heading(args: argparse.Namespace) -> int:
    from .procedures import read_heading
    if args.count is not None and args.count < 1:
        raise UsageError(f"--count {args.count}: must be 1 or more")
    if args.averaging < 1:
        raise UsageError(f"--averaging {args.averaging}: must be 1 or more")
    if not args.interval >= 0:
        raise UsageError(f"--interval {args.interval}: must be 0 or more seconds")
    live = args.count is None and not args.json and sys.stdout.isatty()
    if args.cal and args.raw:
        raise UsageError("--cal and --raw exclude each other: --raw uses no calibration at all")
    file_record = _load_cal_file(args.cal) if args.cal else None
    with _open(args) as board:
        if args.averaging > board.info.max_averaging:
            raise UsageError(f"--averaging {args.averaging}: this board averages at most "
                             f"{board.info.max_averaging}")
        record, source = _calibration_for(board, file_record, args)
        n = 0
        while args.count is None or n < args.count:
            reading = read_heading(board, averaging=args.averaging, flip=not args.no_flip)
            n += 1
            data = reading.as_dict()
            if record is not None:
                data.update(_apply_record_to_reading(board, record, reading))
            data["calibration"] = source
            if args.json:
                print(json.dumps(data, allow_nan=False), flush=True)
            else:
                tilt = (f"  pitch {reading.pitch_deg:+6.1f}  roll {reading.roll_deg:+6.1f}"
                        if reading.pitch_deg is not None else "")
                warn = "  ADC CLIPPED" if reading.clipped else ""
                true = f"  true {data['true_heading_deg']:7.2f}" if "true_heading_deg" in data else ""
                text = (f"heading {data['heading_deg']:7.2f} deg  {data['segment']:2s}{true}{tilt}"
                        f"  {'flipped' if reading.flip else 'NO FLIP'}  calibration: {source}{warn}")
                if live:
                    sys.stdout.write("\r\x1b[K" + text)
                    sys.stdout.flush()
                else:
                    print(text, flush=True)
            if args.count is None or n < args.count:
                board.clock.sleep(args.interval)
    return EXIT_OK


def cmd_stream(args: argparse.Namespace) -> int:
    from .progress import ProgressBar
    from .streaming import record_stream
    if not args.seconds > 0:
        raise UsageError(f"--seconds {args.seconds}: must be positive")
    if args.averaging < 1 or args.period_us < 0:
        raise UsageError("--averaging must be 1 or more and --period-us 0 or more")
    bar = ProgressBar("stream", quiet=not sys.stderr.isatty())
    handle = None
    if args.csv:
        try:
            handle = open(args.csv, "w", encoding="utf-8", newline="")
        except OSError as exc:
            raise UsageError(f"--csv {args.csv}: cannot write: {exc.strerror or exc}") from None
    try:
        with _open(args) as board:
            report = record_stream(board, args.seconds, csv=handle, flip=not args.no_flip, averaging=args.averaging,
                                   period_us=args.period_us,
                                   progress=lambda done, total, note: bar(int(done * 10), int(total * 10), note))
    finally:
        if handle is not None:
            handle.close()
    data = report.as_dict()
    if args.csv:
        data["csv"] = args.csv
    human = (f"{report.samples_received} samples in {report.seconds:.2f} s ({report.rate_per_s:.0f}/s), "
             f"{report.samples_lost} lost by the counter, {report.board_dropped} dropped by the board"
             + (f", CSV {args.csv}" if args.csv else ""))
    _emit(args, human, data)
    return EXIT_OK


def cmd_characterise(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .characterise import characterise
    from .characterise_report import _clean, write_characterisation
    from .progress import ProgressBar
    bar = ProgressBar("characterise", quiet=args.json)
    with _open(args) as board:
        stage = None
        if args.stage:
            from .stages import UnknownStage, open_stage
            try:
                stage = open_stage(args.stage, board)
            except UnknownStage as exc:
                raise UsageError(str(exc)) from None
        result = characterise(board, stage, progress=lambda d, t, note: bar(d, t, note))
    paths = write_characterisation(result, Path(args.out))
    figures = _clean(result.figures)
    figures["files"] = {k: str(v) for k, v in paths.items()}
    lines = [f"{k:44s} {v}" for k, v in figures.items() if k not in ("budget", "files")]
    lines.append(f"report: {paths['html']}")
    _emit(args, "\n".join(lines), figures)
    return EXIT_OK


def _load_cal_file(path: str):
    from firmware_protocol.calibration import CalibrationRecord, CalibrationRecordError
    try:
        text = open(path, encoding="utf-8").read()
    except FileNotFoundError:
        raise UsageError(f"--cal {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"--cal {path}: cannot read: {exc}") from None
    try:
        return CalibrationRecord.from_json_dict(json.loads(text))
    except json.JSONDecodeError as exc:
        raise UsageError(f"--cal {path}: not JSON: {exc.msg} at line {exc.lineno}") from None
    except CalibrationRecordError as exc:
        raise UsageError(f"--cal {path}: {exc}") from None


def _board_record(board: CompassBoard):
    from firmware_protocol.calibration import RECORD_FORMATS, CalibrationRecord, CalibrationRecordError
    stored = board.cal_read()
    if stored is None:
        return None
    fmt, data = stored
    if fmt not in RECORD_FORMATS:
        raise ProtocolError(f"the board holds a calibration of record format {fmt}; this tool reads "
                            f"formats {', '.join(str(f) for f in RECORD_FORMATS)}", port=board.port)
    try:
        record = CalibrationRecord.unpack(data)
    except CalibrationRecordError as exc:
        raise ProtocolError(f"the board's calibration record is not valid: {exc}", port=board.port) from None
    if record.format != fmt:
        raise ProtocolError(f"the board's slot says record format {fmt} but the record says {record.format}",
                            port=board.port)
    return record


def _calibration_for(board: CompassBoard, file_record, args: argparse.Namespace):
    if args.raw:
        return None, "none"
    if file_record is not None:
        return file_record, f"file {args.cal}"
    record = _board_record(board)
    if record is None:
        return None, "none"
    return record, "board"


def _apply_record_to_reading(board: CompassBoard, record, reading) -> dict:
    from .calibration import calibrated_heading_deg
    from .direction import segment_of_heading
    b = np.array(reading.field_a_per_m)
    accel = None
    if record.dims == 3 and len(b) == 3 and board.info.accelerometer:
        accel = np.array(board.read_accel(4).as_tuple())
    if record.dims == 2:
        b = b[:2]
    elif len(b) != 3:
        raise UsageError(f"the calibration is 3-D but the board on {board.port} has axes "
                         f"{''.join(a.name.lower() for a in board.info.axes)}")
    heading = float(calibrated_heading_deg(record, b, accel)[0])
    out = {"heading_deg": heading, "segment": segment_of_heading(heading).name, "uncalibrated_heading_deg":
           reading.heading_deg}
    if record.declination_deg is not None:
        out["true_heading_deg"] = (heading + record.declination_deg) % 360.0
    return out


def cmd_mock(args: argparse.Namespace) -> int:
    from mocks.config import KEYS, MockConfigError, parse_mock_url
    from mocks.firmware import SimulatedBoard

    if args.keys:
        for spec in KEYS:
            print(f"{spec.name:36s} {spec.kind.__name__:6s} {spec.default!s:10s} {spec.doc}")
        return EXIT_OK
    url = args.describe or args.mockport or "mock://"
    if args.line_baud is not None:
        url += ("&" if "?" in url else "?") + f"line_baud={args.line_baud}"
    try:
        if url.lower().startswith("mock-i2c://"):  # the same board as an I2C target: describe it too
            _, config = parse_mock_url(url, scheme="mock-i2c", allow_netloc=True)
        else:
            _, config = parse_mock_url(url)
    except MockConfigError as exc:
        raise UsageError(str(exc)) from None
    if args.describe:
        from mocks.physics import draw_parameters
        params = draw_parameters(config)
        truth = {**params.characterisation_keys(config["preamp_gain"]), "parameters": params.as_dict()}
        _emit(args, "\n".join(f"{k:44s} {v}" for k, v in truth.items() if k != "parameters"), truth)
        return EXIT_OK
    if bool(args.pty) == bool(args.tcp):
        raise UsageError("mock: give exactly one of --pty, --tcp HOST:PORT, --describe MOCKPORT, --keys")
    if args.grbl and not args.pty:
        raise UsageError("mock --grbl serves the simulated turntable on a second pty: use it with --pty")
    if url.lower().startswith("mock-i2c://"):
        raise UsageError("mock --pty/--tcp serve the serial protocol: give a mock:// port string")
    from mocks import server
    board = SimulatedBoard(config)
    if args.pty:
        grbl = None
        if args.grbl:
            from mocks.grbl import GrblSimulator
            grbl = GrblSimulator(board, speed_deg_s=args.grbl_speed, accel_deg_s2=args.grbl_accel)
        server.serve_pty(board, grbl=grbl)
        return EXIT_OK
    host, sep, port_text = args.tcp.rpartition(":")
    if not sep or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise UsageError(f"--tcp {args.tcp!r}: expected HOST:PORT, e.g. 127.0.0.1:0 (0 picks a free port)")
    if host not in ("127.0.0.1", "localhost", "::1") and not host.startswith("127."):
        raise UsageError(f"--tcp {args.tcp!r}: the simulator serves on loopback only (127.0.0.1)")
    try:
        server.serve_tcp(board, host, int(port_text))
    except OSError as exc:
        raise UsageError(f"--tcp {args.tcp!r}: cannot listen: {exc.strerror or exc}") from None
    return EXIT_OK


# --- parser -----------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--port", default=argparse.SUPPRESS,
                        help="device path or pyserial URL (mock:// for the simulator); default $COMPASS_PORT")
    common.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="machine-readable output")
    common.add_argument("--timeout", type=float, default=argparse.SUPPRESS,
                        help="reply deadline per command in seconds, before work time (default 0.25)")

    parser = _Parser(prog="compass-bench", description="Host tool for KMZ52 compass boards (AN00022).",
                     parents=[common])
    parser.add_argument("--version", action="version", version=f"compass-bench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("info", parents=[common], help="identify the board")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("read", parents=[common], help="read raw levels, offset cancelled by flipping")
    p.add_argument("--averaging", type=int, default=16, help="conversions averaged per level (default 16)")
    p.add_argument("--no-flip", action="store_true", help="one polarity only: the bridge offset stays in")
    p.set_defaults(func=cmd_read)

    p = sub.add_parser("heading", parents=[common], help="live heading (or --count N readings)")
    p.add_argument("--count", type=int, help="take N readings and stop (default: live until Ctrl-C)")
    p.add_argument("--averaging", type=int, default=16, help="conversions averaged per level (default 16)")
    p.add_argument("--interval", type=float, default=0.2, help="seconds between live readings (default 0.2)")
    p.add_argument("--no-flip", action="store_true", help="no offset cancellation, for comparison")
    p.add_argument("--cal", metavar="FILE", help="use this calibration (JSON) instead of the board's stored one")
    p.add_argument("--raw", action="store_true", help="use no calibration at all")
    p.set_defaults(func=cmd_heading)

    from . import cli_cal, cli_station
    cli_cal.register(sub, common)
    cli_station.register(sub, common)

    p = sub.add_parser("characterise", parents=[common], help="bench characterisation: every figure, a report")
    p.add_argument("--stage", help="with a stage: non-orthogonality and dS from a rotation")
    p.add_argument("--out", required=True, help="folder for report.html, figures.json and the raw CSVs")
    p.set_defaults(func=cmd_characterise)

    p = sub.add_parser("stream", parents=[common], help="record the board's stream for S seconds (CSV as it goes)")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--csv", metavar="FILE", help="write every sample to this CSV file as it arrives")
    p.add_argument("--no-flip", action="store_true", help="one polarity per sample (no offset cancellation)")
    p.add_argument("--averaging", type=int, default=1)
    p.add_argument("--period-us", type=int, default=0, help="sample period; 0: as fast as the board converts")
    p.set_defaults(func=cmd_stream)

    p = sub.add_parser("mock", parents=[common], help="serve a simulated board on a pty or TCP port")
    p.add_argument("mockport", nargs="?", help="mock://?key=value&... choosing the simulated board")
    p.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal")
    p.add_argument("--tcp", metavar="HOST:PORT", help="serve on loopback TCP (port 0: a free one)")
    p.add_argument("--describe", metavar="MOCKPORT", help="print the true parameters of that simulated board")
    p.add_argument("--keys", action="store_true", help="list every simulator key with its default")
    p.add_argument("--line-baud", type=int, help="pace the board's output as a UART at this baud rate (8N1)")
    p.add_argument("--grbl", action="store_true", help="with --pty: also a GRBL turntable turning this board")
    p.add_argument("--grbl-speed", type=float, default=360.0, help="simulated turntable speed, deg/s")
    p.add_argument("--grbl-accel", type=float, default=1440.0, help="simulated turntable acceleration, deg/s^2")
    p.set_defaults(func=cmd_mock)
    return parser


def _exit_code(exc: CompassError) -> int:
    if isinstance(exc, PortSpecError):
        return EXIT_USAGE
    if isinstance(exc, LinkError):
        return EXIT_LINK
    if isinstance(exc, CompassTimeoutError):
        return EXIT_TIMEOUT
    if isinstance(exc, ProtocolError):
        return EXIT_PROTOCOL
    if isinstance(exc, DeviceError):
        return EXIT_DEVICE
    return EXIT_DEVICE


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        for name, default in (("port", None), ("json", False), ("timeout", 0.25)):
            if not hasattr(args, name):
                setattr(args, name, default)
        if args.command is None:
            parser.print_help()
            return EXIT_USAGE
        if not args.timeout > 0:
            parser.error(f"--timeout {args.timeout}: must be a positive number of seconds")
    except SystemExit as exc:  # argparse's own exits (--help, --version, a usage error)
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except UsageError as exc:
        print(f"compass-bench: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except CompassError as exc:
        print(f"compass-bench: error: {exc}", file=sys.stderr)
        return _exit_code(exc)
    except KeyboardInterrupt:
        print("\ncompass-bench: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_OK
    except Exception as exc:  # a bug: say so in one line; COMPASS_DEBUG=1 shows the traceback
        if os.environ.get("COMPASS_DEBUG"):
            raise
        print(f"compass-bench: internal error: {type(exc).__name__}: {exc} (set COMPASS_DEBUG=1 for the "
              f"traceback and please report it)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
