"""compass-bench commands for calibration and true north: capture, fit, apply, cal, budget, declination."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench.cli.context import (
    CHAMBER_HELP,
    EXIT_OK,
    UsageError,
    add_open_loop_flag,
    board_record,
    check_chamber_spec,
    emit,
    load_cal_file,
    offline_options,
    open_from_args,
    open_stage,
    parse_coil_tempcos,
    port_files,
    run_chamber,
    stage_stopped_on_exit,
    stored_record_for_tempcos,
)
from bench.common.progress import ProgressBar, progress_event
from drivers.errors import ExitCode

if TYPE_CHECKING:  # numpy and the output files load when a command runs, not for --help (issue 28, start-up)
    import numpy as np

    from drivers.stage import Stage


def _finite(value: float, flag: str) -> float:
    if not math.isfinite(value):
        raise UsageError(f"{flag} {value}: must be a finite number")
    return value


# --- capture --------------------------------------------------------------------------------------

def _check_capture_args(args: argparse.Namespace) -> None:
    if args.steps < 4:
        raise UsageError(f"--steps {args.steps}: a rotation needs at least 4 steps (36 recommended)")
    if args.stage is None and not args.free:
        raise UsageError("capture needs --stage STAGE (turntable steps) or --free (turned by hand)")
    if args.tumble_deg and not args.free:
        raise UsageError(f"--tumble-deg {args.tumble_deg}: tumbling is for --free captures (a turntable keeps "
                         f"the board level)")
    _check_capture_numbers(args)
    if args.capture == "continuous" and args.free:
        raise UsageError("--capture continuous records a turntable's turn: use it with --stage, not --free")


def _check_capture_numbers(args: argparse.Namespace) -> None:
    if not 0 <= args.tumble_deg <= 180:
        raise UsageError(f"--tumble-deg {args.tumble_deg}: must be within 0..180 degrees (180: turned over "
                         "in every direction, what an ellipsoid fit needs)")
    if not 0 <= args.interval <= 3600:
        raise UsageError(f"--interval {args.interval}: must be within 0..3600 seconds")
    if args.averaging < 1:
        raise UsageError(f"--averaging {args.averaging}: must be 1 or more")


def _capture_on_stage(board: Any, stage: Stage, args: argparse.Namespace, tilt: Any, progress: Any, mode: Any,
                      into: Any = None) -> Any:
    """The rotation on a turntable: one continuous turn where the stage reports its position moving (or
    --capture continuous asks), else step by step."""
    from bench.cli.context import capture_kind_arg
    from bench.procedures.capture import capture_turntable
    from bench.procedures.turn import CaptureKind, TravelError, capture_continuous, default_capture_kind, plan_turn
    from drivers.stage import as_turning
    kind = capture_kind_arg(args) or default_capture_kind(stage)
    if kind is CaptureKind.CONTINUOUS:
        turning = as_turning(stage)
        if turning is None:
            raise UsageError(f"--capture continuous needs a stage that reports its position while it turns "
                             f"(grbl:PORT), not --stage {args.stage}: use --capture steps")
        try:
            start, end = plan_turn(turning.position_deg or 0.0, turning.travel_window())
        except TravelError as exc:
            raise UsageError(str(exc)) from None
        capture, turn = capture_continuous(board, turning, start, end, mode=mode, progress=progress)
        from bench.station.station import MAX_TURN_ANGLE_SIGMA_DEG
        if not turn.too_uncertain(MAX_TURN_ANGLE_SIGMA_DEG):
            return capture
        print(f"compass-bench: notice: the table's positions while turning were {turn.angle_sigma_deg_median:.1f} "
              f"deg uncertain ({turn.polls} status reports in {turn.turn_s:.0f} s, answered late): capturing at "
              f"rest, step by step", file=sys.stderr)
    angles = [i * 360.0 / args.steps for i in range(args.steps)]
    return capture_turntable(board, stage, angles, averaging=args.averaging, accel_tilt=tilt, progress=progress,
                             mode=mode, into=into)


def cmd_capture(args: argparse.Namespace) -> int:
    import numpy as np

    from bench.algorithms.fit import accel_tilt_from_level
    from bench.common.output import check_distinct, check_output
    from bench.procedures.capture import level_accel

    _check_capture_args(args)
    csv_path = Path(args.csv)
    png = Path(args.png) if args.png else csv_path.with_suffix(".png")
    check_output(csv_path, "--csv")  # both before the board turns: a bad path costs nothing
    check_output(png, "--png")
    check_distinct([("--csv", csv_path), ("--png", png)], port_files(args.port))
    from bench.procedures.measure import MeasurementMode, release_compensation, resolve_mode, use_coil_tempcos
    live = start_live(args, csv_path.name) if args.live else None  # --bind and --token checked before the board
    with open_from_args(args) as board:
        from bench.cli.context import stage_options
        stage = open_stage(args.stage, board, **stage_options(args)) if args.stage else None
        progress: Any = ProgressBar("capture", quiet=args.json)
        if live is not None:
            progress = live.progress_hook(progress)
        mode = resolve_mode(board.info, open_loop=args.open_loop)
        tempcos = None
        if mode is MeasurementMode.OPEN_LOOP:
            release_compensation(board)
        else:  # the coils' tempcos the board's calibration measured (else the note's): the fit's record keeps them
            tempcos = use_coil_tempcos(board, stored_record_for_tempcos(board))
        level = level_accel(board, stage)
        tilt = accel_tilt_from_level(level) if level is not None else None
        into = None if live is None else live.capture
        with stage_stopped_on_exit(stage):
            capture = _run_capture(board, stage, args, tilt, progress, mode, live, into)
        if stage is not None:
            stage.move_to(0.0)
        temperature = (float(np.mean(capture.temperature_c)) if capture.temperature_c
                       else board.read_temperature_c())
        capture.metadata = {"unit": "A/m", "source": "compass-bench capture", "board_serial": board.info.serial_number,
                            "measurement_mode": mode.value, "temperature_c": f"{temperature:.3f}",
                            "rotation": "free" if args.free else "turntable",
                            **(tempcos.metadata() if tempcos is not None else {}), **capture.metadata}
    capture.write_csv(csv_path)
    try:
        data, lines = _capture_report(capture, csv_path, png, tempcos)
    except KeyboardInterrupt:  # the capture is kept: say so, and how to draw what was not drawn
        print(f"\ncompass-bench: interrupted: the capture's {len(capture)} readings are in {csv_path}; its diagram "
              f"{png} was not drawn (compass-bench fit {csv_path} --png {png} draws it)", file=sys.stderr)
        return ExitCode.ABORTED
    emit(args, "\n".join(lines), data)
    if live is not None:
        live.done(data, _live_writer(args, capture, csv_path), capture.metadata.get("board_serial", ""))
    return EXIT_OK


def _live_writer(args: argparse.Namespace, capture: Any, csv_path: Path) -> Any:
    """What the live page's 'write to board' does: the capture's fit as `fit --out` makes it, written as
    `cal write` writes a file (the same checks: another board's or an implausible record is refused; atomic,
    read back). None when the capture gives no calibration."""
    from bench.algorithms.fit import FitRefused
    from bench.records.calibration import record_from_fit
    from firmware_protocol.calibration import CalibrationRecordError
    try:
        fit = capture_fit(capture)
        record = record_from_fit(fit, unit="A/m", created_by=_ascii(f"compass-bench capture {csv_path.name}", 32),
                                 lines=capture.lines, measurement_mode=capture.mode,
                                 board_serial=_ascii(capture.metadata.get("board_serial", ""), 16),
                                 calibration_temperature_c=_capture_temperature(capture),
                                 coil_tempco_pct_per_k=_file_coil_tempcos(capture, fit.dims))
    except (FitRefused, CalibrationRecordError, ValueError):
        return None
    checks = argparse.Namespace(file=f"(the live capture's fit of {csv_path.name})", force=False)

    def write() -> str:
        with open_from_args(args) as board:
            checked = _checked_for_board(record, board, checks)
            generation = board.cal_write(checked.pack(), checked.format)
            return (f"calibration written to {board.info.serial_number} (generation {generation}) and read back "
                    f"identical")
    return write


def _run_capture(board: Any, stage: Any, args: argparse.Namespace, tilt: Any, progress: Any, mode: Any, live: Any,
                 into: Any) -> Any:
    """The rotation: free (by hand) or on the turntable, with --live's page watching."""
    from bench.procedures.capture import capture_free
    if args.free:
        return run_live(live, lambda: capture_free(
            board, args.steps, stage=stage, max_tilt_deg=args.tumble_deg, averaging=args.averaging,
            interval_s=args.interval, accel_tilt=tilt, progress=progress, mode=mode, into=into))
    assert stage is not None  # checked with the arguments above
    return run_live(live, lambda: _capture_on_stage(board, stage, args, tilt, progress, mode, into))


def _capture_report(capture: Any, csv_path: Path, png: Path, tempcos: Any) -> tuple[dict[str, Any], list[str]]:
    """capture's JSON and human lines: coverage, the fit it allows (or why not), the Lissajous PNG written."""
    from bench.algorithms.fit import FitRefused
    from bench.procedures.capture import coverage
    from bench.reports.plots import lissajous_png
    frac, missing = coverage(capture)
    data: dict[str, Any] = {"csv": str(csv_path), "rows": len(capture), "coverage": frac, "missing": missing,
                            "flagged": sum(capture.flagged), "mode": capture.mode,
                            **(tempcos.as_dict() if tempcos is not None else {})}
    raw = capture.field_array()
    corrected = strength = matrix = offset = None
    try:
        fit = capture_fit(capture)
        raw = raw[:, :fit.dims]  # a level turn of a three-axis board is fitted (and drawn) in x and y
        corrected, strength = fit.apply(raw), fit.field_strength
        matrix, offset = fit.matrix, fit.offset
        data["fit_model"] = fit.model.name
        data["field_strength"] = strength
        data["fit_excluded"] = fit.n_excluded
        frac = data["coverage"] = fit.coverage  # the figure the fit judged, not the live display's
    except FitRefused as exc:
        data["fit_refused"] = str(exc)
        data["fit_refused_cause"] = exc.cause
        judged = next((g for g in exc.gates if g.name == "coverage"), None)
        if judged is not None:
            frac = data["coverage"] = judged.value
    lissajous_png(png, raw, corrected, strength=strength, title=f"Lissajous test diagram: {csv_path.name}",
                  matrix=matrix, offset=offset)
    data["png"] = str(png)
    lines = [f"captured {len(capture)} readings to {csv_path} ({missing}, coverage {frac:.0%})"
             + (f", {tempcos.text()}" if tempcos is not None else ""),
             f"Lissajous diagram: {png}"]
    if "fit_refused" in data:
        lines.append(data["fit_refused"])
    return data, lines


def start_live(args: argparse.Namespace, title: str) -> Any:
    """--live: the page served, the capture held until a browser opens it (bench/web/live_capture.py)."""
    from bench.cli.web_cmds import start_live_capture

    return start_live_capture(args, title, capture_fit, stop_when_passed=args.free)


def run_live(live: Any, capture_fn: Callable[[], Any]) -> Any:
    """The capture; with --live, stopped early (the gates passed, or the page asked) and kept."""
    return capture_fn() if live is None else live.run(capture_fn)


def capture_fit(capture: Any) -> Any:
    """The fit a capture's columns call for (fit_capture): what capture reports, and what --live runs as it goes."""
    from bench.algorithms.fit import fit_capture
    return fit_capture(capture.field_array(), heading_deg_known=capture.heading_deg, accel_g=_accel_of(capture),
                       flags=capture.flagged, weights=capture.weight)


def _accel_of(capture) -> np.ndarray | None:
    """Gravity for the 3-D models: the file's accelerometer columns, else its pitch and roll, else None."""
    if capture.z is None:
        return None
    accel = capture.accel_array()
    if accel is not None:
        return accel
    if capture.pitch_deg is None:
        return None
    from bench.records.calibration import accel_from_pitch_roll
    return accel_from_pitch_roll(capture.pitch_deg, capture.roll_deg)


def _gravity_text(capture) -> str:
    """Which columns gave gravity, in the frame they are taken in (said in the fit's output)."""
    from bench.procedures.capture_file import ACCEL_FRAME_TEXT
    if capture.z is None:
        return ""
    if capture.accel_columns:
        both = " (the pitch_deg, roll_deg columns are not used)" if capture.pitch_deg is not None else ""
        return (f"gravity from the accelerometer columns {','.join(capture.accel_columns)}{both}, taken in the board "
                f"frame ({ACCEL_FRAME_TEXT}; --accel-frame maps another)")
    if capture.pitch_deg is not None:
        return "gravity from the pitch_deg, roll_deg columns"
    return ""


# --- offline fit and apply ------------------------------------------------------------------------

def _read_capture(path: str, args: argparse.Namespace | None = None):
    from bench.procedures.capture_file import CaptureFileError, ReadOptions, parse_accel_frame, read_csv
    columns = tuple(c.strip() for c in (getattr(args, "columns", None) or "").split(",") if c.strip())
    if columns and len(columns) not in (2, 3, 6):
        raise UsageError(f"--columns {','.join(columns)}: give the field's x,y or x,y,z columns, optionally "
                         f"followed by the accelerometer's x,y,z (2, 3 or 6 names), such as mx,my,mz,ax,ay,az")
    frame = getattr(args, "accel_frame", None)
    try:
        options = ReadOptions(columns, parse_accel_frame(frame) if frame else None)
        capture = read_csv(path, options)
    except CaptureFileError as exc:
        raise UsageError(str(exc)) from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if frame and not capture.accel_columns:
        raise UsageError(f"--accel-frame {frame}: {path} has no accelerometer columns (ax,ay,az or --columns)")
    return capture


def check_capture_file(path: str) -> None:
    """The input rule for a capture file (a regular file of at most 256 MiB), before it is opened."""
    from bench.common.inputs import InputError, InputKind, check_input
    try:
        check_input(path, path, InputKind.CAPTURE)
    except InputError as exc:
        raise UsageError(str(exc)) from None


MAX_FIELD_VALUE = 1e12  # beyond any field unit a capture is written in (nT, ADC codes included)


def _ascii(text: str, limit: int) -> str:
    """Text for an ASCII-only record field: other characters become '?' (a file name may be any)."""
    return text.encode("ascii", "replace").decode("ascii")[:limit]


def _check_magnitude(field: np.ndarray, name: str) -> None:
    import numpy as np
    biggest = float(np.max(np.abs(field))) if field.size else 0.0
    if not biggest <= MAX_FIELD_VALUE:
        raise UsageError(f"{name}: a field value of {biggest:.3g} is beyond any field unit (at most "
                         f"{MAX_FIELD_VALUE:g}): is a column scaled wrongly?")


def _unit_of(args: argparse.Namespace, capture) -> str:
    """--unit, else the unit the file states ('# unit:' or a column suffix), else "counts" (never a physical unit
    nobody stated); --unit against another unit the file states is refused."""
    if args.unit is not None:
        if capture.unit is not None and capture.unit != args.unit:
            raise UsageError(f"{args.file}: --unit {args.unit}, but the file states {capture.unit} "
                             f"({capture.unit_source or 'its # unit: line'}): give the unit its readings are in, "
                             f"once (drop --unit, or correct the file)")
        return str(args.unit)
    from firmware_protocol.calibration import RECORD_UNITS as FIELD_UNITS  # PROTOCOL.md 5.1: a record's units
    unit = capture.unit or "counts"
    if unit not in FIELD_UNITS:
        raise UsageError(f"{args.file}: '# unit: {unit}' is not a field unit this tool knows "
                         f"({', '.join(FIELD_UNITS)}); give --unit")
    return str(unit)


def _refusal_json(exc, capture, path: str, unit: str) -> dict[str, Any]:
    from bench.records.calibration import excluded_rows
    data = exc.as_dict()
    data["file"] = path
    data["unit"] = unit
    data["excluded"] = excluded_rows(exc.excluded, capture.lines)

    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x
    return clean(data)


def _capture_temperature(capture: Any) -> float | None:
    """The temperature a capture was made at: its rows' mean, else its ``# temperature_c:`` line, else None."""
    if capture.temperature_c:
        import numpy as np
        return float(np.mean(capture.temperature_c))
    try:
        value = float(capture.metadata.get("temperature_c", "nan"))
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _file_coil_tempcos(capture: Any, dims: int) -> dict[str, float] | None:
    """The measured coil tempcos a feedback capture says its fields were converted with (``# coil_tempco_...``,
    source calibration or option), for the record fitted from it: capture and record then share one coil
    scale. None (the note's 0.01 %/K) for any other file."""
    from bench.records.calibration import stated_coil_tempcos
    if capture.mode != "feedback":
        return None
    return stated_coil_tempcos(capture.metadata, "xyz"[:dims]).measured() or None


def _expected_field(args: argparse.Namespace) -> float | None:
    """--expected-field (positive, in the file's unit), with the --expected-field-kind that goes with it."""
    expected = None if args.expected_field is None else _finite(args.expected_field, "--expected-field")
    if expected is not None and expected <= 0:
        raise UsageError(f"--expected-field {expected}: must be positive, in the file's unit")
    if args.expected_field_kind is not None and expected is None:
        raise UsageError("--expected-field-kind goes with --expected-field")
    return expected


def cmd_fit(args: argparse.Namespace) -> int:
    import numpy as np

    from bench.algorithms.fit import FitRefused, fit_capture
    from bench.common.output import check_distinct, check_output, write_atomic
    from bench.records.calibration import record_from_fit
    from firmware_protocol.calibration import CalibrationRecordError
    if args.out:
        check_output(args.out, "--out")
    if args.png:
        check_output(args.png, "--png")
    check_distinct([("--out", args.out), ("--png", args.png)], [("the capture file", args.file)])
    check_capture_file(args.file)
    capture = _read_capture(args.file, args)
    limits = _fit_limits(args)
    progress_event("fit", "read")
    unit = _unit_of(args, capture)
    expected = _expected_field(args)
    field = capture.field_array()
    _check_magnitude(field, args.file)
    try:
        with np.errstate(all="ignore"):
            fit = fit_capture(field, heading_deg_known=capture.heading_deg, accel_g=_accel_of(capture),
                              flags=capture.flagged, weights=capture.weight, expected_strength=expected,
                              expected_kind=args.expected_field_kind, unit=unit, limits=limits,
                              time_s=capture.time_s, field_range=_declared_range(args, capture))
        temperature = _capture_temperature(capture)
        record = record_from_fit(fit, unit=unit, created_by=_ascii(f"compass-bench fit {Path(args.file).name}", 32),
                                 lines=capture.lines, measurement_mode=capture.mode,
                                 board_serial=_ascii(capture.metadata.get("board_serial", ""), 16),
                                 calibration_temperature_c=temperature,
                                 coil_tempco_pct_per_k=_file_coil_tempcos(capture, fit.dims))
    except FitRefused as exc:
        _fit_png(args, field, None, unit)  # the readings, to see why
        if args.json:
            print(json.dumps(_refusal_json(exc, capture, args.file, unit), allow_nan=False))
        raise UsageError(f"{args.file}: {exc}{_gate_option_text(exc.gate.name)}") from None
    except CalibrationRecordError as exc:
        raise UsageError(f"{args.file}: the fit gives no usable calibration: {exc}") from None
    except ValueError as exc:  # a field kind the capture cannot judge
        raise UsageError(f"{args.file}: {exc}") from None
    progress_event("fit", "fitted")
    _fit_png(args, field, fit, unit)
    data = record.to_json_dict()
    _file_report(data["report"], capture)
    if capture.unit is None and args.unit is None:  # "counts" is what the numbers are called, not what they are
        data["report"]["unit_stated"] = False
    if capture.ignored_columns:
        data["report"]["ignored_columns"] = list(capture.ignored_columns)
    if args.out:
        write_atomic(Path(args.out), json.dumps(data, indent=1) + "\n", "--out")
    reasons: dict[str, int] = {}
    for _, reason in fit.excluded:
        reasons[reason] = reasons.get(reason, 0) + 1
    kept_out = ", ".join(f"{n} {r}" for r, n in reasons.items()) or "none"
    coverage = fit.gate("coverage")
    human = (f"model {record.model}, field strength {record.field_strength:.5g} {record.unit}, residual "
             f"{record.residual_rms:.3%}, coverage {record.coverage:.0%}"
             f"{f' (needs {coverage.threshold:.0%})' if coverage else ''}, {record.n_points} points, "
             f"{fit.n_excluded} excluded ({kept_out})\n"
             f"offset {', '.join(f'{x:.5g}' for x in record.offset[:record.dims])} {record.unit}"
             + "".join(f"\n{line}" for line in _file_lines(capture, fit, data["report"])))
    emit(args, human, data)
    return EXIT_OK


# fit's options, one per gate: (option, the FitLimits fields it sets, metavar)
GATE_OPTIONS = (
    ("--max-axis-ratio", ("max_axis_ratio",), "R"),
    ("--min-coverage", ("min_coverage_2d", "min_coverage_3d"), "F"),
    ("--max-residual", ("max_residual_rms",), "F"),
    ("--max-outlier-fraction", ("max_outlier_fraction",), "F"),
    ("--outlier-sigmas", ("outlier_sigmas",), "N"),
    ("--max-direction-imbalance", ("max_direction_imbalance",), "F"),
    ("--max-still-fraction", ("max_still_fraction",), "F"),
    ("--min-points", ("min_points_2d", "min_points_3d"), "N"),
    ("--max-field-deviation", ("max_field_deviation",), "F"),
    ("--max-saturated-fraction", ("max_saturated_fraction",), "F"),
    ("--max-drift", ("max_drift_fraction",), "F"),
)
# a refusal's gate -> the option that moves it
GATE_NAMES = {"axis ratio": "--max-axis-ratio", "coverage": "--min-coverage", "residual": "--max-residual",
              "outlier fraction": "--max-outlier-fraction", "direction imbalance": "--max-direction-imbalance",
              "still fraction": "--max-still-fraction", "points": "--min-points", "points kept": "--min-points",
              "field strength deviation": "--max-field-deviation", "saturated fraction": "--max-saturated-fraction",
              "drift fraction": "--max-drift or --fit-drift"}


def _declared_range(args: argparse.Namespace, capture: Any) -> tuple[float, float] | None:
    """--range LO,HI, else the file's '# range: LO,HI' line: every axis's full scale, in the file's unit."""
    text, source = (args.field_range, "--range") if args.field_range else (capture.metadata.get("range"),
                                                                           "'# range:'")
    if not text:
        return None
    try:
        lo, hi = (float(x) for x in str(text).split(","))
    except ValueError:
        raise UsageError(f"{args.file}: {source} {text}: give the full scale as LO,HI, such as -2048,2047") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise UsageError(f"{args.file}: {source} {text}: LO must be below HI, both finite")
    return lo, hi


def _gate_option_text(gate: str) -> str:
    option = GATE_NAMES.get(gate)
    if option is None:
        return ""
    return (f"; this gate is {option.split(' or ')[0]} (or the --fit-limits file's [fit] table): move it only for a "
            f"sensor that needs it, such as a third-party chip whose axes differ in gain"
            if gate == "axis ratio" else f"; this gate is {option} (or the --fit-limits file's [fit] table)")


def _fit_limits(args: argparse.Namespace) -> Any:
    """FitLimits: the defaults, then --fit-limits FILE's [fit] table, then each gate's option."""
    import dataclasses

    from bench.algorithms.fit_limits import FitLimits, FitLimitsError, check_limit, fit_limits_from_table
    limits = FitLimits()
    try:
        if args.fit_limits:
            import tomllib  # only for a limits file: 6 ms of a fresh process's start-up otherwise

            try:
                data = tomllib.loads(Path(args.fit_limits).read_text(encoding="utf-8"))
            except FileNotFoundError:
                raise UsageError(f"--fit-limits {args.fit_limits}: no such file") from None
            except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
                raise UsageError(f"--fit-limits {args.fit_limits}: not a readable TOML file: {exc}") from None
            if "fit" not in data:
                raise UsageError(f"--fit-limits {args.fit_limits}: no [fit] table (gate = value, such as "
                                 f"max_axis_ratio = 3)")
            limits = fit_limits_from_table(data["fit"], f"--fit-limits {args.fit_limits}")
        changes: dict[str, Any] = {}
        for option, fields, _ in GATE_OPTIONS:
            value = getattr(args, option[2:].replace("-", "_"))
            if value is not None:
                for name in fields:
                    changes[name] = check_limit(name, value, option)
        if args.fit_drift is not None:
            changes["fit_drift"] = args.fit_drift
    except FitLimitsError as exc:
        raise UsageError(str(exc)) from None
    return dataclasses.replace(limits, **changes)


def _file_report(report: dict[str, Any], capture: Any) -> None:
    """What the reader did that the record's report should say: preamble skipped, columns and gravity used (the
    fit's own report says which gates were moved from their defaults)."""
    if capture.preamble:
        report["preamble_lines"] = [{"line": n, "text": t} for n, t in capture.preamble]
    report["columns"] = {"field": list(capture.field_columns), "accelerometer": list(capture.accel_columns)}
    if capture.accel_columns:
        from bench.procedures.capture_file import ACCEL_FRAME_TEXT
        report["accelerometer_frame"] = ACCEL_FRAME_TEXT
    gravity = _gravity_text(capture)
    if gravity:
        report["gravity"] = gravity


def _file_lines(capture: Any, fit: Any, report: dict[str, Any]) -> list[str]:
    out = []
    if capture.preamble:
        first, last = capture.preamble[0][0], capture.preamble[-1][0]
        out.append(f"skipped {len(capture.preamble)} line(s) before the header (line {first}"
                   + (f"-{last}" if last != first else "") + "): " + "; ".join(t for _, t in capture.preamble))
    if report.get("gravity"):
        out.append(report["gravity"])
    if report.get("unit_stated") is False:
        out.append("unit: the file states none (no '# unit:' line, no column suffix such as mx_uT): its numbers are "
                   "shown as counts; give --unit if they are a field unit")
    saturated = sum(1 for _, r in fit.excluded if r == "saturated")
    if saturated:
        out.append(f"{saturated} row(s) excluded as saturated (an axis at its rail: reason 'saturated')")
    out += [n for n in fit.notes if n.startswith("linear drift fitted")]
    if report.get("gates_moved"):
        out.append("gates moved from their defaults: " + ", ".join(
            f"{k} {v['value']} (default {v['default']})" for k, v in report["gates_moved"].items()))
    return [line for line in out if line]


def _fit_png(args: argparse.Namespace, field: np.ndarray, fit, unit: str) -> None:
    """fit --png: the readings raw and corrected (x-y, x-z, y-z for a tumble), the fit's matrix under them."""
    if not args.png:
        return
    from bench.reports.plots import lissajous_png
    title = f"Lissajous test diagram: {Path(args.file).name}" + ("" if fit is not None else " (fit refused)")
    if fit is None:
        lissajous_png(args.png, field, None, title=title, unit=unit)
        return
    lissajous_png(args.png, field, fit.apply(field), strength=fit.field_strength, title=title, unit=unit,
                  matrix=fit.matrix, offset=fit.offset)



def _declination_arg(args: argparse.Namespace) -> float | None:
    if args.declination is not None:
        if args.lat is not None or args.lon is not None:
            raise UsageError("--declination excludes --lat/--lon: give the declination, or the place to compute "
                             "it for, not both")
        if not -180 <= args.declination <= 180:
            raise UsageError(f"--declination {args.declination}: must be within -180..180 (east positive)")
        return args.declination
    if args.lat is not None or args.lon is not None:
        if args.lat is None or args.lon is None:
            raise UsageError("--lat and --lon come together")
        from bench.algorithms.truenorth import wmm_field
        try:
            return wmm_field(args.lat, args.lon, args.alt_km, args.date).declination_deg
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    return None


def cmd_apply(args: argparse.Namespace) -> int:
    from bench.algorithms.direction import segment_of_heading
    from bench.records.calibration import calibrated_heading_deg, check_mode, row_exclusions
    record = load_cal_file(args.cal)
    check_capture_file(args.file)
    capture = _read_capture(args.file, args)
    check_mode(record, capture.mode, f"--cal {args.cal}")  # the file's mode: current columns mean feedback
    if record.dims == 3 and capture.dims != 3:
        raise UsageError(f"{args.file}: the calibration is 3-D but the file has no z column")
    _check_coil_tempcos(record, capture, args)
    declination = _declination_arg(args)
    if declination is None:
        declination = record.declination_deg
    m = capture.field_array()[:, :record.dims]
    _check_scale(record, capture, m, args)
    accel = _accel_of(capture) if record.dims == 3 else None
    headings = calibrated_heading_deg(record, m, accel)
    excluded = row_exclusions(record, m, capture.flagged)
    for i, heading in enumerate(headings):
        row: dict[str, Any] = {"heading_deg": float(heading), "segment": segment_of_heading(float(heading)).name,
                               "tilt_compensated": accel is not None, "excluded": excluded[i]}
        if declination is not None:
            row["true_heading_deg"] = float((heading + declination) % 360.0)
        if capture.heading_deg is not None:
            row["reference_heading_deg"] = capture.heading_deg[i]
        if capture.flagged[i]:
            row["flagged"] = True
        _write_applied_row(args, row)
    return EXIT_OK


APPLY_FIELD_RATIO_MAX = 3.0  # corrected readings this far from the record's field are not the data it was made for


def _check_scale(record: Any, capture: Any, m: Any, args: argparse.Namespace) -> None:
    """Refuse a calibration made for other data: a unit the file states that differs from the record's, or
    readings whose median corrected field is more than 3x from the record's field strength either way (another
    sensor, unit or gain: its offsets would give headings that look fine and are wrong)."""
    import numpy as np

    from bench.records.calibration import UNITLESS, corrected_field
    stated = capture.unit
    if stated and stated not in UNITLESS and record.unit not in UNITLESS and stated != record.unit:
        raise UsageError(f"{args.file}: its readings are in {stated} but the calibration --cal {args.cal} is in "
                         f"{record.unit}: apply a calibration fitted from readings in {stated}")
    magnitude = np.linalg.norm(corrected_field(record, m), axis=1)
    median = float(np.median(magnitude[np.isfinite(magnitude)])) if len(magnitude) else float("nan")
    ratio = median / record.field_strength
    if not 1.0 / APPLY_FIELD_RATIO_MAX <= ratio <= APPLY_FIELD_RATIO_MAX:
        raise UsageError(f"{args.file}: under --cal {args.cal} its readings have a median field of {median:.4g} "
                         f"{record.unit}, {ratio:.3g} times the calibration's {record.field_strength:.4g}: the "
                         f"calibration was made for other data (another sensor, unit or gain); fit this file "
                         f"(compass-bench fit) or apply the calibration made from it")


def _write_applied_row(args: argparse.Namespace, row: dict[str, Any]) -> None:
    if args.json:
        sys.stdout.write(json.dumps(row) + "\n")
        return
    true = f"  true {row['true_heading_deg']:7.2f}" if "true_heading_deg" in row else ""
    out = f"  excluded: {row['excluded']}" if row["excluded"] else ""
    sys.stdout.write(f"{row['heading_deg']:7.2f} deg {row['segment']:2s}{true}{out}\n")


def _check_coil_tempcos(record: Any, capture: Any, args: argparse.Namespace) -> None:
    """A feedback file is applied with the coil scale its fields were converted in: refused where the
    record's measured coil tempcos would have given other fields (by more than 0.001 % of scale at the
    file's temperatures), a warning where they differ by less (at 25 degC a coil's tempco does nothing)."""
    from bench.records.calibration import COIL_SCALE_MISMATCH_MAX, coil_tempco_check
    if capture.mode != "feedback":
        return
    check = coil_tempco_check(record, capture.metadata, "xyz"[:capture.dims], capture.temperature_c)
    if check is None:
        return
    if not check.worst_scale <= COIL_SCALE_MISMATCH_MAX:
        how = (f"at its temperatures that is {check.worst_scale:.3%} of scale" if math.isfinite(check.worst_scale)
               else "and the file states no temperatures")
        raise UsageError(f"{args.file}: {check.describe()}, {how}; record it again with this calibration in "
                         f"the board (cal write), or apply a calibration without measured coil tempcos")
    print(f"compass-bench: warning: {args.file}: {check.describe()}; at its temperatures that is "
          f"{check.worst_scale:.4%} of scale at most: applied", file=sys.stderr)


# --- the board's calibration storage ------------------------------------------------------------------

def _checked_for_board(record: Any, board: Any, args: argparse.Namespace) -> Any:
    """The record to write: refused (exit 2) when broken, or implausible without --force; forced and marked."""
    import dataclasses

    from bench.records.calibration import check_calibration
    check = check_calibration(record, board.info.serial_number, "".join(a.name.lower() for a in board.info.axes))
    if check.broken:
        raise UsageError(f"cal write {args.file}: not written: {check.broken[0]}")
    if check.implausible and not args.force:
        raise UsageError(f"cal write {args.file}: not written: {check.implausible[0]} (--force writes it, marked "
                         f"forced in the record)")
    if check.implausible:
        print(f"compass-bench: warning: writing a forced calibration: {'; '.join(check.implausible)}",
              file=sys.stderr)
        return dataclasses.replace(record, forced=True, format=max(2, record.format))  # format 1 has no flags
    return record


def cmd_cal(args: argparse.Namespace) -> int:
    record = load_cal_file(args.file, "cal write") if args.action == "write" else None
    with open_from_args(args) as board:
        if args.action == "show":
            info = board.cal_info()
            current = board_record(board)
            if current is None:
                emit(args, f"board {board.info.serial_number}: no calibration stored",
                      {"calibration": None, "serial_number": board.info.serial_number})
                return EXIT_OK
            data = current.to_json_dict()
            data["storage"] = {"generation": info.generation, "slot": info.slot, "length": info.length}
            from bench.records.calibration import coil_tempco_text
            tempcos = coil_tempco_text(current)
            emit(args, json.dumps(data, indent=1) + (f"\n{tempcos}" if tempcos else ""), data)
        elif args.action == "write":
            assert record is not None
            record = _checked_for_board(record, board, args)
            generation = board.cal_write(record.pack(), record.format)
            emit(args, f"calibration written to {board.info.serial_number} (generation {generation}) and read "
                        f"back identical", {"written": True, "generation": generation})
        elif args.action == "coil-tempco":
            _store_coil_tempcos(board, args)
        else:
            board.cal_erase()
            emit(args, f"calibration erased on {board.info.serial_number}", {"erased": True})
    return EXIT_OK


def _chamber_tempcos(board: Any, args: argparse.Namespace) -> tuple[dict[str, float], Any]:
    """A chamber run's tempcos to store, by axis name, and the run."""
    from bench.cli.chamber_cmds import run_text
    from bench.cli.context import stage_options
    stage = open_stage(args.stage, board, **stage_options(args)) if args.stage else None
    try:
        run = run_chamber(board, args.chamber, stage, quiet=args.json)
    finally:
        if stage is not None:
            stage.close()
    if not args.json:
        print(run_text(board, run).rsplit("\nstore them:", 1)[0], file=sys.stderr)
    measured = {a.name.lower(): c for a, c in run.measured().items()}
    if not measured:
        raise UsageError("the chamber run measured no coil (" + "; ".join(
            f"{c.axis.name.lower()}: {c.reason}" for c in run.coils) + "): the calibration is unchanged")
    return measured, run


def _store_coil_tempcos(board: Any, args: argparse.Namespace) -> None:
    """cal coil-tempco: the board's stored calibration, with each coil's measured tempco, as a new generation."""
    from bench.procedures.measure import has_compensation_coils
    from firmware_protocol.calibration import CalibrationRecordError
    serial = board.info.serial_number
    given = None if args.coil_tempco is None else parse_coil_tempcos(args.coil_tempco, board.info.axes)
    if not board.info.temperature:
        raise UsageError(f"board {serial} reports no temperature sensor: a coil's tempco is corrected with it, so "
                         f"there is nothing to store (the loop uses the coil factor as reported)")
    if not has_compensation_coils(board.info):
        raise UsageError(f"board {serial} reports no compensation coils: it measures open loop, and coil tempcos "
                         f"correct the feedback loop only")
    current = board_record(board)
    if current is None:
        raise UsageError(f"board {serial} holds no calibration: calibrate it first (the tempcos go into its record)")
    if current.measurement_mode != "feedback":
        raise UsageError(f"board {serial}'s calibration was made in {current.measurement_mode} mode: coil tempcos "
                         f"correct the feedback loop only; calibrate it in feedback mode first")
    tempcos, run = ({a.name.lower(): v for a, v in given.items()}, None) if given is not None else \
        _chamber_tempcos(board, args)
    dropped = sorted(a for a in tempcos if a == "z" and current.dims == 2)
    if dropped:  # a 2-D (level) calibration of a three-axis board uses x and y only
        print("compass-bench: notice: z is not stored: the calibration is 2-D (level), it uses x and y only",
              file=sys.stderr)
    merged = {**current.measured_coil_tempcos(), **{a: v for a, v in tempcos.items() if a not in dropped}}
    try:
        record = current.with_coil_tempcos(merged)
    except CalibrationRecordError as exc:
        raise UsageError(f"cal coil-tempco: not written: {exc}") from None
    generation = board.cal_write(record.pack(), record.format)
    stored = board.cal_read()
    if stored is None or stored[1] != record.pack():
        raise UsageError(f"cal coil-tempco: board {serial} does not hold the record just written")
    data: dict[str, Any] = {"written": True, "generation": generation, "format": record.format,
                            "coil_tempco_pct_per_k": record.measured_coil_tempcos(),
                            "source": "chamber" if run is not None else "option"}
    if run is not None:
        data["chamber_run"] = run.as_dict()
    figures = ", ".join(f"{a} {v:+.6f}" for a, v in record.measured_coil_tempcos().items())
    emit(args, f"coil tempcos ({figures} %/K) stored in {serial}'s calibration (generation {generation}, record "
               f"format {record.format}) and read back identical", data)


# --- budget and declination ---------------------------------------------------------------------------

def _check_budget_figures(args: argparse.Namespace, given: dict[str, Any]) -> None:
    for key, value in given.items():
        if value is not None:
            _finite(float(value), "--" + key.replace("_", "-"))
    if args.adc_bits is not None and not 2 <= args.adc_bits <= 32:
        raise UsageError(f"--adc-bits {args.adc_bits}: must be 2..32")
    if args.signal_fs_pct is not None and not 0 < args.signal_fs_pct <= 100:
        raise UsageError(f"--signal-fs-pct {args.signal_fs_pct}: must be within (0, 100]")
    if args.inclination_deg is not None and not -90 <= args.inclination_deg <= 90:
        raise UsageError(f"--inclination-deg {args.inclination_deg}: must be within -90..90")
    for one, other, example in (("tilt_deg", "inclination_deg", "--tilt-deg 5 --inclination-deg 67"),
                                ("adc_bits", "signal_fs_pct", "--adc-bits 16 --signal-fs-pct 50")):
        if (given[one] is None) != (given[other] is None):
            have, lack = (one, other) if given[one] is not None else (other, one)
            raise UsageError(f"--{have.replace('_', '-')} needs --{lack.replace('_', '-')} too, e.g. {example}")


def cmd_budget(args: argparse.Namespace) -> int:
    from bench.algorithms.budget import budget
    given = {k: getattr(args, k) for k in ("offset_pct", "ds_pct", "beta_deg", "interference_pct",
                                           "declination_error_deg", "tilt_deg", "inclination_deg", "adc_bits",
                                           "signal_fs_pct")}
    _check_budget_figures(args, given)
    if all(v is None for v in given.values()):
        raise UsageError("budget needs at least one error source, e.g. --offset-pct 1 --ds-pct 1 --beta-deg 1")
    try:
        result = budget(**given)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    lines = [f"{name:18s} {value:8.3f} deg" for name, value in result["terms"].items()]
    lines.append(f"{'total (RSS)':18s} {result['total_deg']:8.3f} deg")
    emit(args, "\n".join(lines), result)
    return EXIT_OK


def cmd_declination(args: argparse.Namespace) -> int:
    import sys

    from bench.algorithms.truenorth import wmm_field
    try:
        result = wmm_field(args.lat, args.lon, args.alt_km, args.date)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if result.warning:
        print(f"compass-bench: warning: {result.warning}", file=sys.stderr)
    human = (f"declination {result.declination_deg:+.2f} deg (east positive), inclination "
             f"{result.inclination_deg:+.2f} deg, total {result.total_intensity_nt:.0f} nT, horizontal "
             f"{result.horizontal_intensity_nt:.0f} nT ({result.model}, {result.decimal_year:.3f})")
    emit(args, human, result.as_dict())
    return EXIT_OK


def _unit_flag(p: argparse.ArgumentParser) -> None:
    """fit --unit: the units a calibration record may be in (PROTOCOL.md 5.1), read when fit's parser is built."""
    from firmware_protocol.calibration import RECORD_UNITS
    p.add_argument("--unit", choices=RECORD_UNITS,
                   help="the file's field unit, where the file states none ('# unit:' or a column suffix such as "
                        "mx_uT; another unit than the file states is refused; without any: counts)")


def _gate_flags(p: argparse.ArgumentParser) -> None:
    """fit's gate options, with FitLimits' defaults in their help (read when fit's parser is built)."""
    from bench.algorithms.fit_limits import DEFAULT_LIMITS, LIMIT_HELP
    both = {"--min-coverage": "share of the circle (a level turn, outside its largest gap) or of the sphere's 32 "
                              "equal-area cells (a tumble) the readings must cover",
            "--min-points": "fewest readings a level turn or a tumble needs"}
    for option, fields, metavar in GATE_OPTIONS:
        default = " / ".join(f"{getattr(DEFAULT_LIMITS, f):g}" for f in fields)
        what = both.get(option, LIMIT_HELP[fields[0]].replace(" (a KMZ52 board: 2)", ""))
        p.add_argument(option, type=float, metavar=metavar,
                       help=f"gate: {what} (default {default}" + (", level turn / tumble" if len(fields) > 1 else "")
                            + ("; a KMZ52 board keeps 2, a third-party chip may need 3" if option == "--max-axis-ratio"
                               else "") + ")")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("capture", parents=[common],
                       help="capture a rotation (turntable or free) to CSV + Lissajous PNG")
    p.add_argument("--stage", help="the turntable: mock (the simulated one), manual or grbl:PORT")
    from bench.cli.context import stage_flags
    stage_flags(p)
    p.add_argument("--stage-settle", type=float, default=0.0, help="seconds of mechanical settling after each move")
    p.add_argument("--csv", required=True, help="the CSV file to write")
    p.add_argument("--free", action="store_true", help="turned by hand: no known angles")
    p.add_argument("--steps", type=int, default=36, help="turntable steps, or readings with --free (default 36)")
    p.add_argument("--tumble-deg", type=float, default=0.0,
                   help="with --free on a simulated stage: tilt up to this (pitch to 90, roll to 180: 180 "
                   "turns the board over in every direction)")
    p.add_argument("--interval", type=float, default=0.2, help="seconds between --free readings by hand")
    p.add_argument("--averaging", type=int, default=16, help="conversions averaged per level")
    p.add_argument("--png", help="the Lissajous diagram (default: the CSV's name with .png)")
    p.add_argument("--live", action="store_true", help="watch it in the browser: the readings on the projections "
                   "and the sphere, coverage, the running fit and its gates (--free: stops once every gate passes)")
    from bench.cli.web_cmds import web_flags
    web_flags(p, default_bind="127.0.0.1:8081")
    from bench.cli.context import add_capture_flag
    add_capture_flag(p)
    add_open_loop_flag(p)
    p.set_defaults(func=cmd_capture)

    p = sub.add_parser("fit", parents=[offline_options()], help="fit a calibration to a capture file (offline)")
    p.add_argument("file", help="the capture: a CSV, tab, semicolon or whitespace separated file with a header row "
                                "(x, y, optional z or mx, mag_x, magX and the like, an accelerometer's ax, ay, az, "
                                "pitch_deg, roll_deg, heading_deg, a time column, flagged), '# key: value' lines and "
                                "a logger's preamble lines before it")
    p.add_argument("--expected-field", type=float, help="the field strength expected, in the file's unit")
    p.add_argument("--expected-field-kind", choices=("horizontal", "total"),
                   help="whether --expected-field is the horizontal or the total field (default: horizontal for a "
                        "level turn, total for a tumble with z)")
    p.configure(_unit_flag)
    p.add_argument("--out", help="also write the calibration JSON to this file")
    p.add_argument("--png", metavar="FILE", help="also draw the readings raw and corrected (a tumble: its x-y, x-z "
                                                 "and y-z projections) with the fit's matrix")
    capture_file_flags(p)
    p.add_argument("--fit-limits", metavar="FILE", help="the fit's gates from a TOML file's [fit] table (gate = "
                   "value, names as in FitLimits: max_axis_ratio = 3; a station limits file may carry it); "
                   "the options below override it")
    p.configure(_gate_flags)
    p.add_argument("--range", dest="field_range", metavar="LO,HI",
                   help="every axis's full scale in the file's unit (an ADC's -2048,2047): readings within 0.5 %% of "
                        "either end are saturated (the file's '# range: LO,HI' line says the same)")
    p.add_argument("--fit-drift", dest="fit_drift", action="store_true", default=None,
                   help="beyond --max-drift, fit a linear drift of the offset (the default; the record holds the "
                        "capture's middle offset)")
    p.add_argument("--no-fit-drift", dest="fit_drift", action="store_false",
                   help="beyond --max-drift, refuse the capture as drift rather than fit it")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("apply", parents=[offline_options()],
                       help="headings of a capture file under a calibration (offline)")
    p.add_argument("file", help="the capture CSV file (the columns fit reads)")
    p.add_argument("--cal", required=True, help="calibration JSON")
    capture_file_flags(p)
    _true_north_args(p)
    p.set_defaults(func=cmd_apply)

    p = sub.add_parser("cal", parents=[common], help="the board's stored calibration: show, write FILE, erase, "
                       "coil-tempco (each coil's measured tempco added to it)")
    p.add_argument("action", choices=("show", "write", "erase", "coil-tempco"),
                   help="show the stored record, write FILE into the board (atomic, read back), erase it, or add "
                        "each coil's measured tempco to it")
    p.add_argument("file", nargs="?", help="with write: the calibration JSON")
    p.add_argument("--force", action="store_true", help="with write: write an implausible calibration or "
                   "another board's, marked forced in the record")
    p.add_argument("--coil-tempco", metavar="X,Y[,Z]",
                   help="with coil-tempco: each coil's own field-factor tempco in %%/K, one per axis (an earlier "
                        "chamber run's or characterise's coil_tempco_<axis>_pct_per_k)")
    p.add_argument("--chamber", metavar="SPEC", help="with coil-tempco: measure them now in a chamber run, in "
                   + CHAMBER_HELP.removeprefix("the climatic chamber the board sits in: "))
    p.add_argument("--stage", help="with --chamber: the turntable that holds the board at 45 and 225 deg "
                                   "(mock, manual or grbl:PORT)")
    stage_flags(p)
    p.set_defaults(func=_cal_checked)

    p = sub.add_parser("budget", parents=[offline_options()], help="system error budget (note Table 2, eq. 16)")
    p.add_argument("--offset-pct", type=float, help="Vox = Voy = P %% of the signal amplitude")
    p.add_argument("--ds-pct", type=float, help="sensitivity difference, %%")
    p.add_argument("--beta-deg", type=float, help="non-orthogonality, degrees")
    p.add_argument("--interference-pct", type=float, help="hard iron Hix = Hiy = P %% of He")
    p.add_argument("--declination-error-deg", type=float, help="declination error, degrees")
    p.add_argument("--tilt-deg", type=float, help="tilt, degrees (with --inclination-deg)")
    p.add_argument("--inclination-deg", type=float, help="inclination, degrees")
    p.add_argument("--adc-bits", type=int, help="ADC resolution (with --signal-fs-pct)")
    p.add_argument("--signal-fs-pct", type=float, help="signal amplitude as %% of the ADC's positive full scale")
    p.set_defaults(func=cmd_budget)

    p = sub.add_parser("declination", parents=[offline_options()], help="declination and inclination from WMM2025")
    p.add_argument("--lat", type=float, required=True, help="latitude in degrees, north positive (-90 to 90)")
    p.add_argument("--lon", type=float, required=True, help="longitude in degrees, east positive (-180 to 180)")
    p.add_argument("--alt-km", type=float, default=0.0, help="height above the WGS84 ellipsoid, km")
    p.add_argument("--date", help="YYYY-MM-DD or a decimal year (default today)")
    p.set_defaults(func=cmd_declination)


def capture_file_flags(p: argparse.ArgumentParser) -> None:
    """How fit and apply read a capture file beyond what its own lines say."""
    p.add_argument("--columns", metavar="X,Y[,Z[,AX,AY,AZ]]",
                   help="the file's columns of the field (and an accelerometer's), for names the reader does not "
                        "know (it knows x,y,z, mx,my,mz, mag_x, magX, ax,ay,az, acc_x and the like)")
    p.add_argument("--accel-frame", metavar="MAP",
                   help="the board's x,y,z as the file's accelerometer axes, such as x,-y,-z (default x,y,z: the "
                        "file's accelerometer already in the board frame, x forward, y right, z down, reading "
                        "(0, 0, -1) g level and at rest)")




def _true_north_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--declination", type=float, help="declination, degrees east positive")
    p.add_argument("--lat", type=float, help="latitude for WMM2025 declination")
    p.add_argument("--lon", type=float, help="longitude for WMM2025 declination")
    p.add_argument("--alt-km", type=float, default=0.0, help="with --lat/--lon: height above the WGS84 "
                                                             "ellipsoid, km")
    p.add_argument("--date", help="YYYY-MM-DD or a decimal year (default today)")


def _cal_checked(args: argparse.Namespace) -> int:
    if args.action == "write" and not args.file:
        raise UsageError("cal write needs the calibration file: compass-bench cal write FILE")
    if args.action != "write" and args.file:
        raise UsageError(f"cal {args.action} takes no file")
    if args.action == "coil-tempco":
        _check_coil_tempco_action(args)
    elif args.coil_tempco is not None or args.chamber or args.stage:
        raise UsageError(f"--coil-tempco, --chamber and --stage go with cal coil-tempco, not cal {args.action}")
    return cmd_cal(args)


def _check_coil_tempco_action(args: argparse.Namespace) -> None:
    if (args.coil_tempco is None) == (args.chamber is None):
        raise UsageError("cal coil-tempco needs the figures: --coil-tempco X,Y[,Z] (measured earlier) or "
                         "--chamber SPEC (measure them now), one of the two")
    if args.stage and not args.chamber:
        raise UsageError("--stage goes with --chamber (it holds the board during the chamber run)")
    if args.chamber:
        check_chamber_spec(args.chamber)
