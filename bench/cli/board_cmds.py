"""compass-bench commands that talk to a board: info, read, heading, stream, characterise."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any

from bench.cli.context import (
    EXIT_OK,
    UsageError,
    add_open_loop_flag,
    apply_record_to_reading,
    averaging_of,
    calibration_for,
    emit,
    load_cal_file,
    offline_options,
    open_from_args,
    open_stage,
    parse_coil_tempcos,
    port_files,
    stored_record_for_tempcos,
)
from drivers.errors import ExitCode

if TYPE_CHECKING:  # numpy, the codec and the output files load when a command runs, not for --help
    from firmware_protocol.messages import Axis


def cmd_info(args: argparse.Namespace) -> int:
    with open_from_args(args) as board:
        info = board.info.as_dict()
        info["port"] = board.port
    lines = [f"{k:34s} {v}" for k, v in info.items()]
    emit(args, "\n".join(lines), info)
    return EXIT_OK


PORT_COLUMNS = (("DEVICE", "device"), ("VID:PID", "vid_pid"), ("SERIAL", "serial_number"),
                ("MANUFACTURER", "manufacturer"), ("PRODUCT", "product"), ("LOCATION", "location"),
                ("FIND IT AGAIN WITH", "hwgrep"))


def cmd_ports(args: argparse.Namespace) -> int:
    """The serial ports here with their USB identity, and a hwgrep:// port string for each USB one."""
    from drivers.ports import list_serial_ports
    ports = [p.as_dict() for p in list_serial_ports()]
    human = _ports_table(ports) if ports else \
        "no serial ports found (a simulated board: compass-bench mock --pty, or --port mock://)"
    emit(args, human, {"ports": ports})
    return EXIT_OK


def _ports_table(ports: list[dict[str, Any]]) -> str:
    rows = [[str(p[key] or "-") for _, key in PORT_COLUMNS] for p in ports]
    widths = [max([len(title)] + [len(r[i]) for r in rows]) for i, (title, _) in enumerate(PORT_COLUMNS)]
    table = [[title for title, _ in PORT_COLUMNS]] + rows
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in table)


def _axis_name(axis: Axis) -> str:
    return axis.name.lower()


def _read_open_loop(board: Any, args: argparse.Namespace) -> tuple[dict[str, dict[str, float]], tuple]:
    from bench.algorithms.conditioning import bridge_to_field_a_per_m, flip_signal
    info = board.info
    axes: dict[str, dict[str, float]] = {}
    if args.no_flip:
        raw = board.read_raw(averaging=args.averaging)
        for axis, code in zip(raw.axes, raw.level_code):
            level = info.code_to_bridge_mv_per_v(code)
            axes[_axis_name(axis)] = {"level_code": code, "level_mv_per_v": level,
                                      "field_a_per_m": float(bridge_to_field_a_per_m(level))}
        return axes, raw.clipped
    flipped = board.read_flipped(averaging=args.averaging)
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
    return axes, flipped.clipped


def _read_feedback(board: Any, args: argparse.Namespace) -> tuple[dict[str, dict[str, float]], tuple]:
    from bench.procedures.measure import MeasurementMode, measure_field
    info = board.info
    r = measure_field(board, averaging=args.averaging, mode=MeasurementMode.FEEDBACK)  # the note's 0.01 %/K
    assert r.current_ma is not None and r.offset_code is not None
    axes: dict[str, dict[str, float]] = {}
    for i, axis in enumerate(r.axes):
        axes[_axis_name(axis)] = {
            "current_ma": r.current_ma[i], "field_a_per_m": r.field_a_per_m[i],
            "residual_code": r.signal_code[i], "offset_code": r.offset_code[i],
            "offset_mv_per_v": info.code_to_bridge_mv_per_v(r.offset_code[i]),
        }
    return axes, r.clipped


def cmd_read(args: argparse.Namespace) -> int:
    from bench.procedures.measure import MeasurementMode, release_compensation, resolve_mode, use_coil_tempcos
    if args.averaging is not None and args.averaging < 1:
        raise UsageError(f"--averaging {args.averaging}: must be 1 or more")
    with open_from_args(args) as board:
        info = board.info
        args.averaging = averaging_of(args, board, 16)
        mode = resolve_mode(info, open_loop=args.open_loop or args.no_flip)
        temperature = board.read_temperature_c() if info.temperature else None
        accel = board.read_accel().as_tuple() if info.accelerometer else None
        tempcos = None
        if mode is MeasurementMode.FEEDBACK:  # read applies no calibration: the coils' tempco is the note's
            tempcos = use_coil_tempcos(board)
            axes, clipped = _read_feedback(board, args)
        else:
            release_compensation(board)  # no coil field left on by an earlier feedback run
            axes, clipped = _read_open_loop(board, args)
    data: dict[str, Any] = {
        "port": board.port, "serial_number": info.serial_number, "flip": not args.no_flip, "mode": mode.value,
        "averaging": args.averaging, "temperature_c": temperature, "axes": axes,
        "clipped": [_axis_name(a) for a in clipped],
        "field_note": ("field_a_per_m is minus the coil field factor (corrected to the board temperature) times "
                       "the current that nulls the flipped bridge signal (AN00022 eq. 9), plus the residual"
                       if mode is MeasurementMode.FEEDBACK else
                       "field_a_per_m uses the KMZ52's nominal 16 (mV/V)/(kA/m) and the board's nominal gain"),
    }
    if accel is not None:
        data["accel_g"] = list(accel)
    if tempcos is not None:
        data.update(tempcos.as_dict())
    how = ("single polarity, offset NOT cancelled, open loop" if args.no_flip else
           "offset cancelled by flipping, " + (f"feedback, {tempcos.text()}" if tempcos is not None else "open loop"))
    degc = f"{temperature:.2f} degC" if temperature is not None else "no temperature sensor"
    lines = [f"board {info.serial_number} on {board.port}: {how}, averaging {args.averaging}, {degc}"]
    keys = list(next(iter(axes.values())).keys())
    lines.append("axis " + " ".join(f"{k:>16s}" for k in keys))
    for name, values in axes.items():
        lines.append(f"{name:4s} " + " ".join(f"{values[k]:16.4f}" for k in keys))
    if accel is not None:
        lines.append("accel_g " + " ".join(f"{v:+.4f}" for v in accel))
    if clipped:
        lines.append("WARNING: ADC clipped on " + ",".join(data["clipped"]) + ": those values are not valid")
    emit(args, "\n".join(lines), data)
    return EXIT_OK


def _check_heading_args(args: argparse.Namespace) -> None:
    if args.count is not None and args.count < 1:
        raise UsageError(f"--count {args.count}: must be 1 or more")
    if args.averaging is not None and args.averaging < 1:
        raise UsageError(f"--averaging {args.averaging}: must be 1 or more")
    if not args.interval >= 0:
        raise UsageError(f"--interval {args.interval}: must be 0 or more seconds")
    _check_heading_combinations(args)


def _check_heading_combinations(args: argparse.Namespace) -> None:
    if args.cal and args.raw:
        raise UsageError("--cal and --raw exclude each other: --raw uses no calibration at all")
    if args.coil_tempco is not None and (args.open_loop or args.no_flip):
        raise UsageError("--coil-tempco corrects the feedback loop's coils: drop --open-loop / --no-flip, "
                         "or drop --coil-tempco")


def coil_tempco_override(board: Any, text: str | None, feedback: bool) -> dict[Axis, float] | None:
    """--coil-tempco X,Y[,Z] for the board's feedback loop, one tempco (%/K) per axis; None when not given."""
    if text is None:
        return None
    tempcos = parse_coil_tempcos(text, board.info.axes)
    if not feedback:
        raise UsageError("--coil-tempco corrects the feedback loop's coils, and this board measures open loop "
                         "(no compensation coils)")
    if not board.info.temperature:
        raise UsageError("--coil-tempco needs the board's temperature sensor, and this board reports none")
    return tempcos


def _heading_text(data: dict[str, Any], reading: Any, source: str) -> str:
    tilt = (f"  pitch {reading.pitch_deg:+6.1f}  roll {reading.roll_deg:+6.1f}"
            if reading.pitch_deg is not None else "")
    warn = "".join({"clipped": "  ADC CLIPPED", "upset": "  UPSET (a sensor flipped unprompted)"}[f]
                   for f in reading.flags)
    true = f"  true {data['true_heading_deg']:7.2f}" if "true_heading_deg" in data else ""
    how = "flipped" if reading.flip else "NO FLIP"
    coils = {None: "", "none": " (no temperature sensor: coil factor as reported)"}.get(
        data.get("coil_tempco_source"), f" (coil tempco: {data.get('coil_tempco_source')})")
    return (f"heading {data['heading_deg']:7.2f} deg  {data['segment']:2s}{true}{tilt}"
            f"  {how}, {data['mode'].replace('_', ' ')}{coils}  calibration: {source}{warn}")


def cmd_heading(args: argparse.Namespace) -> int:
    from bench.procedures.measure import (
        MeasurementMode,
        read_heading,
        release_compensation,
        resolve_mode,
        use_coil_tempcos,
    )
    from bench.records.calibration import check_mode
    _check_heading_args(args)
    live = args.count is None and not args.json and sys.stdout.isatty()
    file_record = load_cal_file(args.cal) if args.cal else None
    with open_from_args(args) as board:
        args.averaging = averaging_of(args, board, 16)
        mode = resolve_mode(board.info, open_loop=args.open_loop or args.no_flip)
        record, source = calibration_for(board, file_record, args)
        if record is not None:  # never a correction of one mode on readings of the other
            check_mode(record, mode.value, "the board's calibration" if source == "board" else f"--cal {args.cal}")
        if mode is MeasurementMode.OPEN_LOOP:
            release_compensation(board)
        feedback = mode is MeasurementMode.FEEDBACK
        override = coil_tempco_override(board, args.coil_tempco, feedback)
        # the coils' tempcos: --coil-tempco > the record's measured ones > the note's 0.01 %/K
        tempcos = use_coil_tempcos(board, record, override) if feedback else None
        n = 0
        while args.count is None or n < args.count:
            reading = read_heading(board, averaging=args.averaging, flip=not args.no_flip, mode=mode)
            n += 1
            data = reading.as_dict()
            if tempcos is not None:
                data.update(tempcos.as_dict())
            if record is not None:
                data.update(apply_record_to_reading(board, record, reading))
            data["calibration"] = source
            if args.json:
                print(json.dumps(data, allow_nan=False), flush=True)
            elif live:
                sys.stdout.write("\r\x1b[K" + _heading_text(data, reading, source))
                sys.stdout.flush()
            else:
                print(_heading_text(data, reading, source), flush=True)
            if args.count is None or n < args.count:
                board.clock.sleep(args.interval)
    return EXIT_OK


EXIT_INTERRUPTED = ExitCode.ABORTED


def _feedback_hold(board: Any, args: argparse.Namespace) -> Any:
    """Feedback (the default where the board has coils): null the field at rest and hold the currents
    through the stream, with the loop gain as the scale reference and the coil tempcos of the board's
    stored calibration (else the note's 0.01 %/K); None for an open-loop stream."""
    from bench.procedures.measure import (
        MeasurementMode,
        feedback_tracker,
        release_compensation,
        resolve_mode,
        use_coil_tempcos,
    )
    from bench.procedures.streaming import FeedbackHold
    info = board.info
    if resolve_mode(info, open_loop=args.open_loop or args.no_flip) is MeasurementMode.OPEN_LOOP:
        release_compensation(board)
        return None
    tempcos = use_coil_tempcos(board, stored_record_for_tempcos(board))  # before the loop learns its gain
    tracker = feedback_tracker(board)
    reading = tracker.measure(averaging=board.clamp_averaging(16))  # a small board averages less (§4.5)
    if reading.flagged or reading.current_ma is None:
        raise UsageError("the field at rest could not be nulled (a coil or the ADC at its limit): stream with "
                         "--open-loop")
    factors = tuple(info.coil_field_factor_a_per_m_per_ma[info.axes.index(a)] for a in reading.axes)
    held = tuple(info.dac_code_to_ma(tracker.code(a)) for a in reading.axes)  # the loop may have nudged them
    return FeedbackHold(held, factors, tuple(tracker.gain.get(a, 1.0) for a in reading.axes),
                        float(reading.temperature_c if reading.temperature_c is not None else 25.0), tempcos)


def cmd_stream(args: argparse.Namespace) -> int:
    from bench.common.output import PartialFile, check_distinct
    from bench.common.progress import ProgressBar
    from bench.common.signals import sigterm_as_interrupt
    from bench.procedures.streaming import record_stream
    if not args.seconds > 0:
        raise UsageError(f"--seconds {args.seconds}: must be positive")
    if (args.averaging is not None and args.averaging < 1) or args.period_us < 0:
        raise UsageError("--averaging must be 1 or more and --period-us 0 or more")
    out = PartialFile(args.csv, "--csv") if args.csv else None  # checked before the port is opened
    if out is not None:
        check_distinct([("--csv", args.csv), ("--csv", out.partial)], port_files(args.port))
    bar = ProgressBar("stream", quiet=not sys.stderr.isatty())

    def _progress(done: float, total: float, note: str) -> None:
        bar(int(done * 10), int(total * 10), note)
        if out is not None:
            out.tick()  # whole lines reach the disk at least twice a second, data or not

    with sigterm_as_interrupt():
        try:
            with open_from_args(args) as board:
                args.averaging = averaging_of(args, board, 1)
                hold = _feedback_hold(board, args)
                report = record_stream(board, args.seconds, csv=out, flip=not args.no_flip, averaging=args.averaging,
                                       period_us=args.period_us,
                                       progress=lambda done, total, note: _progress(done, total, note),
                                       feedback=hold)
        except KeyboardInterrupt:
            if out is not None and out.opened:
                out.finish()  # what was recorded until the interrupt is the CSV
                print(f"compass-bench: interrupted: the samples recorded so far are in {args.csv}", file=sys.stderr)
                return EXIT_INTERRUPTED
            raise
        except BaseException:
            kept = out.abandon() if out is not None else None
            if kept is not None:
                print(f"compass-bench: the samples recorded before the error are in {kept}; {args.csv} is untouched",
                      file=sys.stderr)
            raise
    if out is not None:
        out.finish()
    if args.period_us and report.sample_period_us != args.period_us:
        print(f"compass-bench: notice: --period-us {args.period_us}: the board streams at its own period, "
              f"{report.sample_period_us} us", file=sys.stderr)
    emit(args, *_stream_summary(report, hold, args.csv))
    if report.board_sent and report.samples_received * 2 < report.board_sent:
        print(f"compass-bench: error: received {report.samples_received} of the {report.board_sent} samples the "
              f"board sent ({report.samples_received / report.board_sent:.0%}, {report.bad_frames} damaged frames): "
              f"the line loses or corrupts most of them (check the cable, the baud rate, the port)", file=sys.stderr)
        return int(ExitCode.LINK)  # README, "Exit codes": the link failed: less than half of what was sent came
    return EXIT_OK


def _stream_summary(report: Any, hold: Any, csv: str | None) -> tuple[str, dict[str, Any]]:
    """stream's human line and JSON: the counts, the coil tempcos a feedback stream converted with, the CSV."""
    data = report.as_dict()
    tempcos = hold.coil_tempcos if hold is not None else None
    if tempcos is not None:
        data.update(tempcos.as_dict())
    if csv:
        data["csv"] = csv
    human = (f"{report.samples_received} samples in {report.seconds:.2f} s ({report.rate_per_s:.0f}/s), "
             f"{report.samples_lost} lost by the counter, {report.board_dropped} dropped by the board"
             + (f", {tempcos.text()}" if tempcos is not None else "") + (f", CSV {csv}" if csv else ""))
    return human, data


def cmd_characterise(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bench.common.output import check_distinct, check_output_dir
    from bench.common.progress import ProgressBar
    from bench.procedures.characterise import characterise
    from bench.procedures.measure import MeasurementMode
    from bench.reports.characterise_report import _clean, write_characterisation
    check_output_dir(args.out, "--out", names=("figures.json", "report.html"))  # before 11 s of measuring
    check_distinct([("--out", Path(args.out) / name) for name in ("figures.json", "report.html")],
                   port_files(args.port))
    bar = ProgressBar("characterise", quiet=args.json)
    with open_from_args(args) as board:
        stage = None
        if args.stage:
            stage = open_stage(args.stage, board)
        result = characterise(board, stage, progress=lambda d, t, note: bar(d, t, note),
                              mode=MeasurementMode.OPEN_LOOP if args.open_loop else None,
                              station=args.station_id or "", operator=args.operator or "",
                              stage_name=args.stage or "")
    paths = write_characterisation(result, Path(args.out))
    figures = _clean(result.figures)
    figures["files"] = {k: str(v) for k, v in paths.items()}
    figures["traceability"] = result.trace
    lines = [f"{k:44s} {v}" for k, v in figures.items() if k not in ("budget", "files", "traceability")]
    lines.append(f"report: {paths['html']}")
    emit(args, "\n".join(lines), figures)
    return EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add this module's commands to the parser."""
    p = sub.add_parser("info", parents=[common], help="identify the board")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("ports", parents=[offline_options()],
                       help="list serial ports with their USB identity (VID:PID, serial number), to match a board "
                            "with --port hwgrep://SER=...")
    p.set_defaults(func=cmd_ports)

    p = sub.add_parser("read", parents=[common], help="read raw levels, offset cancelled by flipping")
    p.add_argument("--averaging", type=int, default=None,
                   help="conversions averaged per level (default 16, or the board's max_averaging if less)")
    p.add_argument("--no-flip", action="store_true", help="one polarity only: the bridge offset stays in (open loop)")
    add_open_loop_flag(p)
    p.set_defaults(func=cmd_read)

    p = sub.add_parser("heading", parents=[common], help="live heading (or --count N readings)")
    p.add_argument("--count", type=int, help="take N readings and stop (default: live until Ctrl-C)")
    p.add_argument("--averaging", type=int, default=None,
                   help="conversions averaged per level (default 16, or the board's max_averaging if less)")
    p.add_argument("--interval", type=float, default=0.2, help="seconds between live readings (default 0.2)")
    p.add_argument("--no-flip", action="store_true", help="no offset cancellation, for comparison (open loop)")
    add_open_loop_flag(p)
    p.add_argument("--cal", metavar="FILE", help="use this calibration (JSON) instead of the board's stored one")
    p.add_argument("--raw", action="store_true", help="use no calibration at all")
    p.add_argument("--coil-tempco", metavar="X,Y[,Z]",
                   help="each compensation coil's own field-factor tempco in %%/K, one per axis, in place of the "
                        "calibration's measured ones or the note's 0.01 (e.g. from a chamber run)")
    p.set_defaults(func=cmd_heading)

    p = sub.add_parser("characterise", parents=[common], help="bench characterisation: every figure, a report")
    p.add_argument("--stage", help="with a stage: non-orthogonality and dS from a rotation (soft iron included)")
    p.add_argument("--out", required=True, help="folder for report.html, figures.json and the raw CSVs")
    p.add_argument("--operator", help="who measured: recorded in the report's traceability")
    p.add_argument("--station-id", help="the bench or station: recorded in the report's traceability")
    add_open_loop_flag(p)
    p.set_defaults(func=cmd_characterise)

    p = sub.add_parser("stream", parents=[common], help="record the board's stream for S seconds (CSV as it goes)")
    p.add_argument("--seconds", type=float, default=10.0, metavar="S", help="how long to record, in seconds")
    p.add_argument("--csv", metavar="FILE", help="write every sample to this CSV file as it arrives")
    p.add_argument("--no-flip", action="store_true", help="one polarity per sample (no offset cancellation)")
    p.add_argument("--averaging", type=int, default=None, help="conversions averaged per level (default 1)")
    p.add_argument("--period-us", type=int, default=0, help="sample period; 0: as fast as the board converts")
    add_open_loop_flag(p)
    p.set_defaults(func=cmd_stream)
