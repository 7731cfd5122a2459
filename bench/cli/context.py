"""The shared ground of every compass-bench command: exit codes, port opening, output, calibration look-up,
the flags every command with a --stage shares.

Command modules (board_cmds, cal_cmds, chamber_cmds, conformance_cmds, station_cmds, mock_cmds, web_cmds)
import this module; app builds the parser from them. Three command modules use another's work, inside the
functions that need it: cal_cmds the live capture page and its flags (web_cmds) and the chamber run's text
(chamber_cmds), web_cmds the station file's set-up (station_cmds). Ports and stages open through
bench.station (ports, stages: the one registry), which integrations use too.

Every user mistake ends in one line on stderr and a non-zero
exit code (README, "Exit codes"); a traceback means a bug in this tool.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import sys
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, NoReturn

# light at import: the error classes and timing defaults alone; numpy, the ports, the driver and the codec load
# when a command uses them (`compass-bench --help` builds its parser from these modules; issue 28, start-up)
from drivers.errors import CompassError, ExitCode, PortSpecError, ProtocolError
from drivers.timing import DEFAULT_RESET_WAIT_S

if TYPE_CHECKING:
    from drivers import CompassBoard

if TYPE_CHECKING:
    from drivers.stage import Stage

EXIT_OK = ExitCode.OK
EXIT_USAGE = ExitCode.USAGE  # bad arguments, port string, profile or file
EXIT_LINK = ExitCode.LINK  # the port cannot be opened or failed
EXIT_TIMEOUT = ExitCode.TIMEOUT  # nothing answered in time
EXIT_PROTOCOL = ExitCode.PROTOCOL  # something answered, but not the protocol
EXIT_DEVICE = ExitCode.DEVICE  # the board answered with an error
EXIT_BAD_CALIBRATION = ExitCode.BAD_CALIBRATION  # the board's stored calibration cannot be used
EXIT_INTERNAL = ExitCode.INTERNAL

MOCK_HINT = "the built-in simulated board is --port mock:// (e.g. 'mock://?profile=typical&seed=1')"


class UsageError(Exception):
    """A mistake in what the user asked for; exits with EXIT_USAGE."""

    exit_code = EXIT_USAGE


class Parser(argparse.ArgumentParser):
    """argparse with the tool's exit code for a usage error, and a 'did you mean' for a mistyped command,
    choice or option (bench/cli/suggest.py)."""

    def configure(self, add: Callable[[argparse.ArgumentParser], None]) -> None:
        """Add arguments through ``add(self)``. A command's parser (bench.cli.app.CommandParser) calls it when
        the command is used, so what ``add`` imports for its defaults and choices loads only then (start-up)."""
        add(self)

    def complete(self) -> argparse.ArgumentParser:
        """This parser with every command (bench.cli.app may build one with the named command's alone)."""
        return self

    def add_argument(self, *args: Any, **kwargs: Any) -> argparse.Action:
        """argparse's, whose check of the argument's metavar makes a formatter not sized to the terminal: sizing it
        imported shutil, and with it bz2 and lzma, at every start (issue 28); help is sized as before."""
        self.__dict__["_checking_metavar"] = True  # not setattr: a CommandParser defers that until it is built
        try:
            return super().add_argument(*args, **kwargs)
        finally:
            self.__dict__["_checking_metavar"] = False

    def _get_formatter(self) -> argparse.HelpFormatter:
        if self.__dict__.get("_checking_metavar"):
            try:
                return self.formatter_class(prog=self.prog, width=80)  # type: ignore[call-arg]
            except TypeError:  # a formatter class that takes no width: as argparse makes it
                pass
        return super()._get_formatter()

    def parse_args(self, args: Any = None, namespace: Any = None) -> Any:
        from bench.cli.suggest import unrecognized
        argv = list(sys.argv[1:] if args is None else args)
        parsed, extras = self.parse_known_args(argv, namespace)
        if extras:  # the other commands too: an unknown option here may be one of theirs
            command, message = unrecognized(self.complete(), argv, extras)
            command.error(message)
        return parsed

    def error(self, message: str) -> NoReturn:
        from bench.cli.suggest import invalid_choice
        self.exit(EXIT_USAGE, f"{self.prog}: error: {invalid_choice(message)} (see '{self.prog} --help')\n")


def emit(args: argparse.Namespace, human: str, data: dict[str, Any]) -> None:
    """Print the human text, or with --json the data as one JSON line."""
    if args.json:
        print(json.dumps(data, allow_nan=False))
    else:
        print(human)


def available_ports() -> str:
    """The serial ports this machine lists, for a helpful error message."""
    try:
        from serial.tools import list_ports
        ports = [f"{p.device} ({p.description})" if p.description and p.description != "n/a" else p.device
                 for p in list_ports.comports()]
    except Exception:  # listing is a courtesy; never fail because of it
        ports = []
    return ", ".join(ports) if ports else "none found"


@functools.cache  # one parent for all of them, as the board's common options are: a parser costs a millisecond
def offline_options() -> argparse.ArgumentParser:
    """The common options of a command that talks to no board (fit, apply, results, ...): --json. The others take
    these and the board's own (--port, --timeout, ...), which such a command's help then does not list."""
    parent = Parser(add_help=False)
    parent.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="machine-readable output")
    return parent


def port_of(args: argparse.Namespace) -> str:
    """--port, else $COMPASS_PORT, else a usage error that lists what there is."""
    port = args.port or os.environ.get("COMPASS_PORT", "")
    if not port:
        raise UsageError(f"no port given: use --port PORT or set COMPASS_PORT; serial ports here: "
                         f"{available_ports()}; {MOCK_HINT}")
    return port


def port_files(port: str | None, flag: str = "--port") -> list[tuple[str, str]]:
    """The files a port string names (a simulated board's nvm_file and profile file), as (label, path):
    inputs no output of the command may be (bench.common.output.check_distinct)."""
    port = port or os.environ.get("COMPASS_PORT", "")
    if not port.lower().startswith(("mock:", "mock-i2c:")):
        return []
    import urllib.parse
    try:
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(port).query)
    except ValueError:
        return []  # the port's own parser says what is wrong with it
    return [(f"{flag} {key}=", path) for key in ("nvm_file", "profile") for path in query.get(key, []) if path]


def sqlite_file(url: str | None) -> str | None:
    """The file of a sqlite:/// results URL (an input of every command that takes --db), or None."""
    if not url:
        return None
    from bench.station.results import ResultsError, parse_db_url
    try:
        kind, target = parse_db_url(url)
    except ResultsError:
        return None
    return target if kind == "sqlite" else None


def open_from_args(args: argparse.Namespace) -> CompassBoard:
    """The board named by --port, with the command's --timeout and --reset-wait."""
    return open_port(port_of(args), timeout_s=args.timeout,
                     reset_wait_s=getattr(args, "reset_wait", DEFAULT_RESET_WAIT_S))


def averaging_of(args: argparse.Namespace, board: CompassBoard, default: int) -> int:
    """--averaging if given (checked against the board), else ``default`` cut to what the board allows."""
    if args.averaging is None:
        return board.clamp_averaging(default)
    if args.averaging > board.info.max_averaging:
        raise UsageError(f"--averaging {args.averaging}: this board averages at most {board.info.max_averaging}")
    return int(args.averaging)


def open_port(port: str, **kwargs: Any) -> CompassBoard:
    """Any port string the tool accepts (bench.station.ports); a mistyped URL scheme is refused with the closest
    known one."""
    from bench.cli.suggest import unknown_scheme
    from bench.station.ports import open_port as open_any_port
    from bench.station.ports import simulator_urls
    simulator_urls()  # mock:// is a known scheme from here on
    if problem := unknown_scheme(port):
        raise PortSpecError(problem, port=port)
    return open_any_port(port, **kwargs)


def open_stage(spec: str, board: CompassBoard, **kwargs: Any) -> Any:
    """The stage named by --stage (bench.station.registry); an unknown name is a usage error. ``labgrid``: the
    turntable of the labgrid target the board was opened through (--lg-env)."""
    from bench.station.stages import UnknownStage
    from bench.station.stages import open_stage as _open_stage
    try:
        return _open_stage(spec, board, **kwargs)
    except UnknownStage as exc:
        raise UsageError(f"{exc}{_stage_hint(spec)}") from None


def check_stage(spec: str, where: str = "") -> None:
    """A stage name checked before anything is opened (a usage error, with the closest name, as open_stage)."""
    from bench.station.stages import UnknownStage, check_stage_spec
    try:
        check_stage_spec(spec)
    except UnknownStage as exc:
        raise UsageError(f"{where}{exc}{_stage_hint(spec)}") from None


def _stage_hint(spec: str) -> str:
    """' (did you mean X?)' for a --stage: the closest stage's form for a typo ('grb' -> grbl:PORT), that
    stage's form for a known name without its part ('grbl' -> grbl:PORT), nothing for a known one written
    as it should be (--stage mock on a port that is not the simulator: no 'did you mean mock?')."""
    import difflib

    from bench.station.registry import Kind, schemes
    known = schemes(Kind.STAGE)
    name = spec.split(":", 1)[0]
    if name not in known:
        close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
        return f" (did you mean {known[close[0]].form}?)" if close else ""
    form = known[name].form
    return f" (did you mean {form}?)" if ":" in form and ":" not in spec else ""


# --- flags every command that takes --stage shares (station, cal, chamber, web) -----------------------

def capture_kind_arg(args: argparse.Namespace) -> Any:
    """--capture as a CaptureKind, or None (continuous where the stage reports its position moving)."""
    from bench.procedures.turn import CaptureKind
    return CaptureKind(args.capture) if getattr(args, "capture", None) else None


def add_capture_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--capture", choices=("continuous", "steps"),
                   help="record the rotation while the table turns one revolution (continuous: the default on a "
                        "stage that reports its position moving, GRBL) or stop at each step (steps: the default "
                        "otherwise, e.g. manual)")


def stage_options(args: argparse.Namespace) -> dict[str, Any]:
    """The --stage-* flags, as open_stage takes them (a bad number is a usage error, whatever the stage)."""
    for flag, value in (("--stage-reply-timeout", args.stage_reply_timeout), ("--stage-timeout", args.stage_timeout),
                        ("--stage-tolerance", args.stage_tolerance)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(f"{flag} {value}: must be a positive, finite number")
    return {"axis": args.stage_axis, "settle_s": getattr(args, "stage_settle", 0.0),
            "reply_timeout_s": args.stage_reply_timeout, "move_timeout_s": args.stage_timeout,
            "tolerance_deg": args.stage_tolerance, "unlock": args.stage_unlock}


def stage_flags(p: argparse.ArgumentParser) -> None:
    """The GRBL turntable's flags, for every command that takes --stage."""
    p.add_argument("--stage-axis", default="X", type=str.upper, choices=("X", "Y", "Z", "A"),
                   help="GRBL axis of the turntable: X (default), Y or Z; A only on a 4-axis controller (grblHAL): "
                        "stock GRBL 1.1 has 3 axes")
    p.add_argument("--stage-timeout", type=float, metavar="S",
                   help="GRBL: deadline of each move in seconds (default: from the controller's $110 and $120)")
    p.add_argument("--stage-reply-timeout", type=float, default=2.0, metavar="S",
                   help="GRBL: seconds to wait for each ok and status report (default 2)")
    p.add_argument("--stage-tolerance", type=float, metavar="DEG",
                   help="GRBL: how close to the target a move must end (default and minimum: half a step, "
                        "from $100)")
    p.add_argument("--stage-unlock", action="store_true",
                   help="GRBL: unlock a controller found in Alarm ($X), e.g. the $22 homing lock; only after "
                        "checking the table")


@contextlib.contextmanager
def stage_stopped_on_exit(stage: Stage | None) -> Iterator[None]:
    """Whatever ends the block (Ctrl-C, SIGTERM, an error) while ``stage`` is moving stops it first (GRBL: feed
    hold, then reset) and says so on stderr; the exception goes on."""
    try:
        yield
    except BaseException:
        if stage is not None and stage.moving:
            try:
                stage.stop()
                print("compass-bench: the turntable was moving: stopped (feed hold, then reset)", file=sys.stderr)
            except Exception as exc:  # the first error is the one to report; this one is said beside it
                print(f"compass-bench: the turntable was moving and could not be stopped: {exc}", file=sys.stderr)
        raise


def load_cal_file(path: str, flag: str = "--cal") -> Any:
    """A calibration JSON file given with --cal (or ``flag``); a bad one is a usage error."""
    from bench.common.inputs import InputError, InputKind, read_json
    from firmware_protocol.calibration import CalibrationRecord, CalibrationRecordError
    try:
        record = CalibrationRecord.from_json_dict(read_json(path, f"{flag} {path}", InputKind.CALIBRATION))
    except InputError as exc:
        raise UsageError(str(exc)) from None
    except CalibrationRecordError as exc:
        raise UsageError(f"{flag} {path}: {exc}") from None
    problem = unusable_calibration(record)
    if problem:
        raise UsageError(f"{flag} {path}: {problem}")
    return record


MAX_CAL_ENTRY = 1e6  # a correction matrix scales by a few at most; 1e308 would overflow the first product
MAX_CAL_CONDITION = 1e6  # a matrix this close to singular throws the heading away


def unusable_calibration(record: Any) -> str:
    """Why a calibration record cannot give a heading (singular or huge matrix, huge offset), or ''."""
    import numpy as np
    dims = int(record.dims)
    for name in ("matrix", "rotation", "accel_alignment"):
        m = np.array(getattr(record, name), dtype=float)[:dims, :dims]
        if not np.all(np.isfinite(m)) or float(np.max(np.abs(m))) > MAX_CAL_ENTRY:
            return f"the {name} has entries beyond {MAX_CAL_ENTRY:g}: not a calibration of a compass"
        with np.errstate(all="ignore"):
            condition = float(np.linalg.cond(m))
        if not condition <= MAX_CAL_CONDITION:
            return f"the {name} is singular (condition number {condition:.3g}): it cannot correct a reading"
    offset = np.array(record.offset, dtype=float)[:dims]
    if not np.all(np.isfinite(offset)) or float(np.max(np.abs(offset))) > 1e12:
        return "the offset is beyond 1e12: not a calibration of a compass"
    return ""


def _unpack_stored(board: CompassBoard, fmt: int, data: bytes) -> Any:
    """The record in a board's calibration slot; ProtocolError for a format or contents this tool cannot read."""
    from firmware_protocol.calibration import RECORD_FORMATS, CalibrationRecord, CalibrationRecordError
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


def board_record(board: CompassBoard) -> Any:
    """The calibration record stored in the board, or None (also for a board without calibration storage)."""
    if not board.info.calibration_storage:
        return None
    stored = board.cal_read()
    if stored is None:
        return None
    record = _unpack_stored(board, *stored)
    from bench.records.calibration import check_calibration
    check = check_calibration(record, board.info.serial_number, "".join(a.name.lower() for a in board.info.axes))
    if check.broken:
        raise StoredCalibrationError(f"the board's stored calibration cannot be used: {check.broken[0]} (write a "
                                     f"new one, or 'compass-bench cal erase')", port=board.port)
    if check.implausible or record.forced:
        why = "; ".join(check.implausible) or "it was written with --force"
        print(f"compass-bench: warning: {board.port}: the stored calibration is used, but {why}", file=sys.stderr)
    return record


class StoredCalibrationError(CompassError):
    """The board holds a calibration that can give no heading (non-finite, singular, other axes)."""

    exit_code = EXIT_BAD_CALIBRATION


def calibration_for(board: CompassBoard, file_record: Any, args: argparse.Namespace) -> tuple[Any, str]:
    """The record to use (--raw: none; --cal: the file; else the board's) and where it came from."""
    if args.raw:
        return None, "none"
    if file_record is not None:
        from bench.records.calibration import check_calibration, unit_problem
        if problem := unit_problem(file_record):  # the other broken records are refused where they fail
            raise UsageError(f"--cal {args.cal}: {problem}")
        check = check_calibration(file_record, board.info.serial_number,
                                  "".join(a.name.lower() for a in board.info.axes))
        if check.implausible:  # as for a stored record: another board's offsets and coil tempcos are not this one's
            print(f"compass-bench: warning: --cal {args.cal} is used, but {'; '.join(check.implausible)}",
                  file=sys.stderr)
        return file_record, f"file {args.cal}"
    record = board_record(board)
    if record is None:
        return None, "none"
    return record, "board"


def stored_record_for_tempcos(board: CompassBoard) -> Any:
    """The board's stored calibration for its coils' tempcos alone (a stream, a capture: no heading is
    corrected), or None; one that cannot be used is a warning, not a refusal: the note's 0.01 %/K then."""
    try:
        return board_record(board)
    except (StoredCalibrationError, ProtocolError) as exc:
        print(f"compass-bench: warning: {board.port}: the coils' tempcos are the note's 0.01 %/K: {exc}",
              file=sys.stderr)
        return None


OPEN_LOOP_HELP = ("measure open loop, off the bridge sensitivity (it drifts -0.31 %%/K), instead of through the "
                  "electro-magnetic feedback loop, the default where the board has compensation coils")


def add_open_loop_flag(p: argparse.ArgumentParser) -> None:
    """--open-loop, the same on every command that measures a field."""
    p.add_argument("--open-loop", action="store_true", help=OPEN_LOOP_HELP)


def apply_record_to_reading(board: CompassBoard, record: Any, reading: Any) -> dict[str, Any]:
    """The calibrated heading (and true heading) of one reading under a record."""
    import numpy as np

    from bench.algorithms.direction import segment_of_heading
    from bench.records.calibration import calibrated_heading_deg
    b = np.array(reading.field_a_per_m)
    accel = None
    if record.dims == 3 and len(b) == 3 and board.info.accelerometer:
        accel = np.array(reading.accel_g if getattr(reading, "accel_g", None) is not None
                         else board.read_accel(4).as_tuple())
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





def parse_coil_tempcos(text: str, axes: tuple[Any, ...], flag: str = "--coil-tempco") -> dict[Any, float]:
    """X,Y[,Z]: each compensation coil's own field-factor tempco (%/K), one per axis of the board, as
    {Axis: %/K}; anything else is a usage error naming what would be right."""
    # the note's 0.01 %/K; a figure ten times that is not a coil's (the calibration record refuses it too)
    from firmware_protocol.calibration import COIL_TEMPCO_LIMIT_PCT_PER_K as COIL_TEMPCO_RANGE_PCT_PER_K
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    names = ",".join(a.name.lower() for a in axes)
    if len(values) != len(axes) or not all(abs(v) <= COIL_TEMPCO_RANGE_PCT_PER_K for v in values):
        raise UsageError(f"{flag} {text}: give one tempco in %/K per axis ({names}), each within "
                         f"±{COIL_TEMPCO_RANGE_PCT_PER_K:g} (the note's figure is 0.01), e.g. 0.0105,0.0096")
    return dict(zip(axes, values, strict=True))


CHAMBER_HELP = ("the climatic chamber the board sits in: mock (the in-process simulated board's temperature) or "
                "mock-control:HOST:PORT (a simulator process's control endpoint, the 'control:' line of "
                "compass-bench mock)")


def check_chamber_spec(spec: str) -> None:
    """A --chamber spec this tool does not know is a usage error (nothing opened yet)."""
    from bench.station.chamber import ChamberSpecError, check_spec
    try:
        check_spec(spec)
    except ChamberSpecError as exc:
        raise UsageError(str(exc)) from None


def run_chamber(board: Any, spec: str, stage: Any, quiet: bool, progress: Any = None) -> Any:
    """The chamber run on ``board`` in the chamber ``spec`` names; refused with the true cause."""
    from bench.common.progress import ProgressBar
    from bench.station.chamber import ChamberRunRefused, ChamberSpecError, chamber_run, open_chamber
    try:
        chamber = open_chamber(spec, board)
    except ChamberSpecError as exc:
        raise UsageError(str(exc)) from None
    bar = progress or ProgressBar("chamber", quiet=quiet)
    try:
        return chamber_run(board, chamber, stage, progress=lambda d, t, note: bar(d, t, note))
    except ChamberRunRefused as exc:
        raise UsageError(str(exc)) from None


def exit_code_for(exc: BaseException) -> int:
    """The exit code an error carries (README, "Exit codes"); EXIT_DEVICE for a driver error without one."""
    code = getattr(exc, "exit_code", None)
    if isinstance(code, int):
        return code
    return EXIT_DEVICE if isinstance(exc, CompassError) else EXIT_INTERNAL
