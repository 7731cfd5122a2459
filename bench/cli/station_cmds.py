"""compass-bench commands of the production station: calibrate, verify, results."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench.cli.context import (
    CHAMBER_HELP,
    EXIT_OK,
    UsageError,
    add_capture_flag,
    add_open_loop_flag,
    capture_kind_arg,
    check_chamber_spec,
    emit,
    offline_options,
    open_port,
    open_stage,
    parse_coil_tempcos,
    port_files,
    port_of,
    run_chamber,
    sqlite_file,
    stage_flags,
    stage_options,
)
from bench.common.progress import ProgressBar
from bench.station import DEFAULT_DB_URL
from bench.station.outcome import EXIT_FAIL, AbortSwitch, RunAborted, Verdict, worst_exit_code
from drivers.errors import ExitCode

if TYPE_CHECKING:  # the limits, the results store and the output files load when a command runs: not for --help,
    # nor for the other commands (`info` builds this module's parsers too; issue 28, start-up)
    from bench.station.limits import Limits
    from bench.station.results import ResultsStore
    from drivers.stage import Stage
    from firmware_protocol.messages import Axis

EXIT_BOARD_FAILED = EXIT_FAIL  # kept for callers of the earlier name
MAX_DB_INTEGER = 2 ** 63 - 1  # SQLite's and PostgreSQL's BIGINT


@dataclass(frozen=True)
class Fixture:
    name: str
    port: str
    stage: str
    mounting_deg: float = 0.0  # the board's heading when the turntable is at 0
    power: str = ""  # the fixture's power switch (bench.station.power spec), "" for none


def _limits(path: str | None) -> Limits:
    from bench.station.limits import LimitsError, load_limits
    try:
        return load_limits(path)
    except LimitsError as exc:
        raise UsageError(str(exc)) from None


def _store(url: str, must_exist: bool = False) -> ResultsStore:
    """The results database; must_exist: read-only (results), which never creates or changes a file."""
    from bench.station.results import ResultsBusy, ResultsError, ResultsStore
    try:
        return ResultsStore(url, read_only=must_exist)
    except ResultsBusy:
        raise  # exit 3: locked by another process past the bounded wait
    except ResultsError as exc:
        raise UsageError(str(exc)) from None


def _station_file(path: str) -> dict[str, Any]:
    """A --station file's table; a usage error for a missing file, bad TOML or a key it does not know."""
    import tomllib

    from bench.common.inputs import InputError, InputKind, read_input_text
    try:
        station = tomllib.loads(read_input_text(path, f"--station {path}", InputKind.STATION))
    except InputError as exc:
        raise UsageError(str(exc)) from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"--station {path}: not valid TOML: {exc}") from None
    unknown = sorted(set(station) - {"station_id", "operator", "db", "limits", "fixture", "stage_axis",
                                     "deadline_s"})
    if unknown:
        raise UsageError(f"--station {path}: unknown key {unknown[0]!r}")
    return station


def _fixture_flags(specs: list[str], start: int) -> list[Fixture]:
    """--fixture PORT=STAGE flags, numbered on from ``start``."""
    out = []
    for i, spec in enumerate(specs, start=start):
        port, sep, stage = spec.rpartition("=")
        if not sep or not port or not stage:
            raise UsageError(f"--fixture {spec!r}: expected PORT=STAGE, e.g. /dev/ttyUSB0=grbl:/dev/ttyACM0")
        out.append(Fixture(str(i), port, stage))
    return out


def _fixtures(args: argparse.Namespace) -> tuple[list[Fixture], dict]:
    station: dict[str, Any] = {}
    fixtures: list[Fixture] = []
    if args.station:
        station = _station_file(args.station)
        fixtures += [_station_fixture(args.station, i, f) for i, f in enumerate(station.get("fixture", []), start=1)]
    fixtures += _fixture_flags(args.fixture or [], start=len(fixtures) + 1)
    if args.port:
        if not args.stage:
            raise UsageError("calibrate needs --stage STAGE with --port (mock, manual or grbl:PORT)")
        fixtures.insert(0, Fixture("1", args.port, args.stage, power=getattr(args, "power", None) or ""))
    if not fixtures:
        raise UsageError("calibrate needs a board: --port PORT --stage STAGE, --fixture PORT=STAGE, or --station FILE")
    return _with_power(fixtures, args), station


def _station_fixture(path: str, i: int, f: Any) -> Fixture:
    """One [[fixture]] of a station file."""
    if not isinstance(f, dict) or "port" not in f or "stage" not in f:
        raise UsageError(f"--station {path}: [[fixture]] {i} needs port and stage")
    mounting = f.get("mounting_deg", 0.0)
    if isinstance(mounting, bool) or not isinstance(mounting, (int, float)) or not -360 <= mounting <= 360:
        raise UsageError(f"--station {path}: [[fixture]] {i} mounting_deg must be a number of degrees, -360..360")
    power = f.get("power", "")
    if not isinstance(power, str):
        raise UsageError(f"--station {path}: [[fixture]] {i} power must be a string, e.g. "
                         f"\"mock-control:127.0.0.1:4000\"")
    return Fixture(str(f.get("name", i)), str(f["port"]), str(f["stage"]), float(mounting), power)


def _with_power(fixtures: list[Fixture], args: argparse.Namespace) -> list[Fixture]:
    """--power given to the only fixture; every fixture's switch spec checked before any board is opened."""
    power = getattr(args, "power", None)  # a command without --power (station serve) reads only the station file
    if power and not args.port:
        if len(fixtures) != 1:
            raise UsageError(f"--power {power}: with several fixtures, give each its own power = \"...\" in "
                             f"the --station file")
        fixtures = [dataclasses.replace(fixtures[0], power=power)]
    from bench.station.power import PowerSpecError, check_spec
    for f in fixtures:
        try:
            if f.power:
                check_spec(f.power)
        except PowerSpecError as exc:
            raise UsageError(str(exc)) from None
    return fixtures


def _show_step(bar: ProgressBar, step: str, done: int, total: int, note: str) -> None:
    """A station step's progress: a step with a count of its own (36 capture steps, 8 verify angles) by
    that count; one without (a fit) by its place among the run's steps, not as "0/1"."""
    from bench.station.station import STEPS
    if total > 1:
        bar(done, total, f"{step} {note}".strip())
    else:
        place = f" (step {STEPS.index(step) + 1} of {len(STEPS)})" if step in STEPS else ""
        bar.note(f"{step}{place} {note}".strip())


@dataclass(frozen=True)
class FixtureRun:
    """A run that started at a fixture and was recorded."""

    fixture: str
    run: Any  # bench.station.results.RunRecord
    run_id: int
    cycle: int


@dataclass(frozen=True)
class FixtureNotRun:
    """A fixture whose board never started a run (its port failed, or did not come back)."""

    fixture: str
    error: BaseException


FixtureOutcome = FixtureRun | FixtureNotRun


def _run_fixture(fixture: Fixture, cycles: int, args: argparse.Namespace, limits: Limits, store: ResultsStore,
                 out_dir: Path, settings_kw: dict, outcomes: list[FixtureOutcome], lock: threading.Lock, quiet: bool,
                 prefix: str, abort: AbortSwitch) -> None:
    import time

    from bench.reports.report import mark_reports_aborted
    from bench.station.liverun import LiveRun, reconcile
    from bench.station.station import StationSettings, calibrate_board
    from drivers import LinkError, StageFault

    def say(text: str) -> None:
        with lock:
            print(f"{prefix}{text}", file=sys.stderr, flush=True)

    ever_opened = False  # only a port seen before is waited for: a wrong name fails at once
    for cycle in range(1, cycles + 1):
        if abort.requested.is_set():
            with lock:
                outcomes.append(FixtureNotRun(fixture.name, RunAborted("stopped before this board's run")))
            break
        port = fixture.port.replace("{n}", str(cycle))
        bar = ProgressBar(f"{prefix}calibrate", quiet=quiet)

        finish = _finisher(fixture.name, cycle, args, store, out_dir, outcomes, lock, prefix, say, bar)
        done = False
        waited_since: float | None = None
        while not done and not abort.requested.is_set():
            try:
                board = open_port(port, timeout_s=args.timeout)
            except LinkError as exc:
                # unplugged: a clear line, then wait for the fixture to come back (--replug-wait)
                now = time.monotonic()
                if waited_since is None:
                    say(f"compass-bench: error: {exc}")
                    if args.replug_wait <= 0 or not ever_opened:
                        with lock:
                            outcomes.append(FixtureNotRun(fixture.name, exc))
                        break
                    say(f"waiting up to {args.replug_wait:g} s for {port} to come back")
                    waited_since = now
                elif now - waited_since > args.replug_wait:
                    say(f"compass-bench: error: {port} did not come back within {args.replug_wait:g} s")
                    with lock:
                        outcomes.append(FixtureNotRun(fixture.name, exc))
                    break
                time.sleep(0.2)
                continue
            ever_opened = True
            if waited_since is not None:
                say(f"{port} is back: resuming this fixture")
                waited_since = None
            try:
                stage = open_stage(fixture.stage, board, connect=False, log=say, **stage_options(args))
            except StageFault as exc:  # the stage's port never opened: one line, no run, no retry
                board.close()
                if exc.exit_code == ExitCode.USAGE:
                    raise UsageError(str(exc)) from None
                if prefix:  # beside other fixtures; alone, the command ends with this error and its code
                    say(f"compass-bench: error: {exc}")
                with lock:
                    outcomes.append(FixtureNotRun(fixture.name, exc))
                return
            live = LiveRun(store, say)
            try:
                power = _power_switch(fixture, board)
                settings = StationSettings(fixture=fixture.name, mounting_deg=fixture.mounting_deg, **settings_kw)
                # a dead run here is closed first, and its report, if it got that far, says so too
                mark_reports_aborted(out_dir, reconcile(store, settings.station_id, fixture.name, board, say))
                coil_tempcos_before_capture(board, stage, args, bar)
                outcome = calibrate_board(board, stage, limits, settings, abort=abort, finish=finish,
                                          progress=functools.partial(_show_step, bar), power=power, live=live)
            finally:
                live.close()
                try:
                    stage.close()
                except Exception:  # the run is recorded; a stage that will not close is not a second verdict
                    pass
                board.close()
            done = True
            if outcome.link_lost and args.replug_wait > 0 and not abort.requested.is_set():
                say(f"compass-bench: error: {outcome.run.error} (the board is run again when the port returns)")
                waited_since = time.monotonic()
                done = False


def _chamber_tempcos(board: Any, stage: Stage, spec: str, bar: Any) -> dict[Axis, float]:
    """Each coil's tempco from a chamber run now; a usage error when the run measured one not."""
    if not stage.connected:
        stage.connect()
    progress = None if bar is None else (lambda d, t, note: bar(d, t, f"chamber {note}"))
    run = run_chamber(board, spec, stage, quiet=True, progress=progress)
    missing = [c for c in run.coils if c.tempco_pct_per_k is None]
    if missing:  # the record would hold a measured figure beside the note's: say so, calibrate nothing
        raise UsageError("--chamber: the chamber run measured no tempco for " + "; ".join(
            f"{c.axis.name.lower()} ({c.reason})" for c in missing) + ": not calibrated; run it again on the "
            "stage, or give --coil-tempco")
    tempcos: dict[Axis, float] = run.measured()
    return tempcos


def _finisher(fixture: str, cycle: int, args: argparse.Namespace, store: ResultsStore, out_dir: Path,
              outcomes: list[FixtureOutcome], lock: threading.Lock, prefix: str, say: Callable[[str], None],
              bar: ProgressBar) -> Callable[[Any], None]:
    """The end of one run: report, record, then print (Ctrl-C is held off until all three are done)."""
    from bench.reports.report import board_report
    from bench.station.station import banner

    def finish(outcome: Any) -> None:
        bar.note("report")
        html_path, _ = board_report(outcome, out_dir)  # first: a run in the database always has its report
        bar.note("record")
        run_id = _record_or_journal(store, outcome.run, out_dir, say)  # before the next board: the truth
        run = outcome.run
        if run.verdict is Verdict.ERROR:
            say(f"compass-bench: error: {run.error} (recorded as ERROR: no verdict on the board)")
        with lock:
            outcomes.append(FixtureRun(fixture, run, run_id, cycle))
            if args.json:
                data = run.as_dict()
                data["report_html"] = str(html_path)
                data["run_id"] = run_id
                print(json.dumps(data), flush=True)
            else:
                print(banner(run.verdict, run.board_serial, run.failed_limits, run.failed_step,
                             run.calibration_state, run.error), flush=True)
                print(f"{prefix}report: {html_path}", flush=True)
    return finish


def _record_or_journal(store: ResultsStore, run: Any, out_dir: Path, say: Callable[[str], None]) -> int:
    """The run committed to the database; where that fails, kept in the journal beside it and said so (0)."""
    from bench.station.liverun import journal_path, write_journal
    try:
        return store.record(run)
    except Exception as exc:  # the database gone or locked past the wait: the finished run must not be lost
        path = journal_path(store, out_dir)
        write_journal(path, run)
        from bench.station.results import redact_text
        say(f"compass-bench: error: run {run.run_uuid[:8]} could not be recorded in the database "
            f"({redact_text(str(exc), store.url)}): kept in "
            f"{path}, which the next calibrate writes into the database")
        return 0


def coil_tempcos_before_capture(board: Any, stage: Stage, args: argparse.Namespace, bar: Any = None) -> None:
    """calibrate --coil-tempco / --chamber: each coil's own tempco set in the board's feedback loop before the
    station runs, so the capture converts with it and the record written carries it (record format 3)."""
    text, spec = getattr(args, "coil_tempco", None), getattr(args, "chamber", None)
    if text is None and spec is None:
        return
    from bench.procedures.measure import has_compensation_coils, resolve_mode
    flag = "--coil-tempco" if text is not None else "--chamber"
    if not board.info.temperature:
        raise UsageError(f"{flag}: board {board.info.serial_number} reports no temperature sensor, which a coil's "
                         f"tempco is corrected with: calibrate it without {flag}")
    if not has_compensation_coils(board.info) or resolve_mode(board.info, _mode_arg(args)).value != "feedback":
        raise UsageError(f"{flag}: board {board.info.serial_number} reports no compensation coils: it measures "
                         f"open loop, and coil tempcos correct the feedback loop only")
    tempcos = parse_coil_tempcos(text, board.info.axes) if text is not None else \
        _chamber_tempcos(board, stage, str(spec), bar)
    from bench.procedures.measure import use_coil_tempcos
    use_coil_tempcos(board, override=tempcos)


def _power_switch(fixture: Fixture, board: Any) -> Any:
    """The fixture's power switch (bench.station.power), or None; a spec it does not know is a usage error."""
    if not fixture.power:
        return None
    from bench.station.power import PowerSpecError, open_power_switch
    try:
        return open_power_switch(fixture.power, board)
    except PowerSpecError as exc:
        raise UsageError(str(exc)) from None


def _check_calibrate_args(args: argparse.Namespace) -> None:
    from bench.station.station import min_capture_steps
    if args.boards < 1:
        raise UsageError(f"--boards {args.boards}: must be 1 or more")
    if args.steps < min_capture_steps():
        raise UsageError(f"--steps {args.steps}: the fit needs at least {min_capture_steps()} turntable steps "
                         f"to cover the circle (default 36)")
    if args.steps > 3600:
        raise UsageError(f"--steps {args.steps}: at most 3600 turntable steps (default 36)")
    if not 0 <= args.stage_settle <= 600:
        raise UsageError(f"--stage-settle {args.stage_settle}: must be within 0..600 seconds")
    stage_options(args)  # the --stage-* numbers, checked before anything is opened or written
    _check_station_waits(args)
    _check_coil_tempco_args(args)


def _check_station_waits(args: argparse.Namespace) -> None:
    if not 0 <= args.replug_wait <= 86400:
        raise UsageError(f"--replug-wait {args.replug_wait}: must be within 0..86400 seconds")
    if args.deadline is not None and not (math.isfinite(args.deadline) and args.deadline > 0):
        raise UsageError(f"--deadline {args.deadline:g}: must be a positive number of seconds (default 900)")
    if not (math.isfinite(args.power_off) and 0 <= args.power_off <= 600):
        raise UsageError(f"--power-off {args.power_off:g}: must be within 0..600 seconds")


def _check_coil_tempco_args(args: argparse.Namespace) -> None:
    """--coil-tempco and --chamber: one board's figures, for the feedback loop (checked before any board opens)."""
    if args.coil_tempco is None and args.chamber is None:
        return
    flag = "--coil-tempco" if args.coil_tempco is not None else "--chamber"
    if args.coil_tempco is not None and args.chamber is not None:
        raise UsageError("--coil-tempco and --chamber both give the coils' tempcos: the figures measured earlier, "
                         "or a chamber run now; give one")
    _check_one_feedback_board(args, flag)
    if args.chamber is not None:
        check_chamber_spec(args.chamber)


def _check_one_feedback_board(args: argparse.Namespace, flag: str) -> None:
    if args.open_loop:
        raise UsageError(f"{flag} corrects the feedback loop's coils: drop --open-loop, or {flag}")
    if args.fixture or args.station or (args.coil_tempco is not None and args.boards > 1):
        raise UsageError(f"{flag}: one board's figures; give it with --port PORT --stage STAGE (one fixture"
                         + (", --boards 1)" if args.coil_tempco is not None else ")"))


def _settings_kw(args: argparse.Namespace, station: dict[str, Any]) -> dict[str, Any]:
    flag = getattr(args, "deadline", None)
    deadline = flag if flag is not None else station.get("deadline_s", 900.0)
    if isinstance(deadline, bool) or not isinstance(deadline, (int, float)) or not 0 < deadline < math.inf:
        raise UsageError(f"--station {args.station}: deadline_s must be a positive number of seconds")
    return {"station_id": args.station_id or station.get("station_id", "station"),
            "operator": args.operator or station.get("operator", ""), "capture_steps": args.steps,
            "mode": _mode_arg(args), "deadline_s": float(deadline),
            "power_off_s": getattr(args, "power_off", 1.0), "capture": capture_kind_arg(args)}


def _run_fixtures(fixtures: list[Fixture], run_one: Callable[[Fixture, str], None], errors: list[BaseException],
                  lock: threading.Lock) -> None:
    """One fixture in this thread; several each in a thread of its own, joined so Ctrl-C reaches this one."""
    if len(fixtures) == 1:
        run_one(fixtures[0], "")
        return

    def worker(fixture: Fixture) -> None:
        try:
            run_one(fixture, f"[fixture {fixture.name}] ")
        except BaseException as exc:  # one fixture's failure must not stop the others
            errors.append(exc)
            with lock:
                print(f"[fixture {fixture.name}] compass-bench: error: {exc}", file=sys.stderr, flush=True)

    threads = [threading.Thread(target=worker, args=(f,), name=f"fixture-{f.name}") for f in fixtures]
    for thread in threads:
        thread.start()
    for thread in threads:
        while thread.is_alive():  # joined in slices, so Ctrl-C reaches the main thread's handler
            thread.join(0.2)


def _last_verdicts(runs: list[FixtureRun]) -> list[Verdict]:
    """Each board's verdict: a board run again after its link came back has its last run as its outcome."""
    last: dict[tuple[str, int], Verdict] = {}
    for o in runs:
        last[(o.fixture, o.cycle)] = o.run.verdict
    return list(last.values())


def _raise_what_stopped_the_station(errors: list[BaseException], runs: list[FixtureRun],
                                    not_run: list[BaseException], one_fixture_not_aborted: bool) -> None:
    """A usage error found by a fixture's run; or, with one fixture that started no run, the port's own
    error and exit code (3, 4, 5)."""
    usage = [e for e in errors if isinstance(e, UsageError)]
    if usage:
        raise usage[0]
    if not runs and not_run and one_fixture_not_aborted:
        raise not_run[0]


def _not_run_verdicts(not_run: list[BaseException], errors: list[BaseException]) -> list[Verdict]:
    """A fixture that never started or did not come back, beside others that ran: the station failed (or was
    stopped, for one stopped by the operator)."""
    return [Verdict.ABORTED if isinstance(e, RunAborted) else Verdict.ERROR for e in not_run] + \
        [Verdict.ERROR] * len(errors)


def _station_exit_code(outcomes: list[FixtureOutcome], errors: list[BaseException], fixtures: list[Fixture],
                       aborted: bool) -> int:
    """The worst outcome of the station's runs (README, "Exit codes")."""
    runs = [o for o in outcomes if isinstance(o, FixtureRun)]
    not_run = [o.error for o in outcomes if isinstance(o, FixtureNotRun)]
    _raise_what_stopped_the_station(errors, runs, not_run, len(fixtures) == 1 and not aborted
                                    and not any(isinstance(e, RunAborted) for e in not_run))
    verdicts = _last_verdicts(runs) + _not_run_verdicts(not_run, errors)
    if aborted and not verdicts:  # stopped before any board: nothing recorded, and the exit says so
        verdicts.append(Verdict.ABORTED)
    return worst_exit_code(verdicts)


def cmd_calibrate(args: argparse.Namespace) -> int:
    """The production station: every board of every fixture calibrated, recorded, reported."""
    from bench.common.output import check_distinct, check_output_dir
    from bench.reports.report import station_report
    from bench.station.results import summarise

    _check_calibrate_args(args)
    fixtures, station = _fixtures(args)
    limits = _limits(args.limits or station.get("limits"))
    out_dir = Path(args.out)
    check_output_dir(out_dir, "--out", names=("station-summary.html",))  # before any board is calibrated
    db_url = args.db or station.get("db") or DEFAULT_DB_URL
    check_distinct([("--out", out_dir / "station-summary.html")],
                   [("--db", sqlite_file(db_url)), ("--station", args.station),
                    ("--limits", args.limits or station.get("limits")),
                    *(f for fixture in fixtures for f in port_files(fixture.port, f"fixture {fixture.name} port"))])
    store = _store(db_url)
    from bench.station.liverun import journal_path, replay_journal
    replay_journal(store, journal_path(store, out_dir), lambda text: print(text, file=sys.stderr, flush=True))
    settings_kw = _settings_kw(args, station)
    outcomes: list[FixtureOutcome] = []
    errors: list[BaseException] = []
    lock = threading.Lock()
    quiet = args.json or len(fixtures) > 1
    abort = AbortSwitch()

    def run_one(fixture: Fixture, prefix: str) -> None:
        _run_fixture(fixture, args.boards, args, limits, store, out_dir, settings_kw, outcomes, lock, quiet,
                     prefix, abort)

    with abort:
        _run_fixtures(fixtures, run_one, errors, lock)
    if len(fixtures) > 1 or args.boards > 1:
        mine = {o.run.run_uuid for o in outcomes if isinstance(o, FixtureRun)}
        rows = [r for r in store.runs() if r["run_uuid"] in mine]
        path = station_report(summarise(rows), rows, out_dir / "station-summary.html",
                              source=f"this calibrate run ({len(rows)} runs)")
        if not args.json:
            print(f"station summary: {path}")
    store.close()
    return _station_exit_code(outcomes, errors, fixtures, abort.requested.is_set())


def _mode_arg(args: argparse.Namespace) -> Any:
    """--open-loop: the open-loop mode; otherwise None, the board's default (feedback where it has coils)."""
    from bench.procedures.measure import MeasurementMode
    return MeasurementMode.OPEN_LOOP if args.open_loop else None


def cmd_verify(args: argparse.Namespace) -> int:
    from bench.station.station import verify_board

    if not args.stage:
        raise UsageError("verify needs --stage STAGE (mock, manual or grbl:PORT)")
    limits = _limits(args.limits)
    board = open_port(port_of(args), timeout_s=args.timeout)
    with board:
        stage = open_stage(args.stage, board, **stage_options(args))
        try:
            verdict, rows, points = verify_board(board, stage, limits, mode=_mode_arg(args))
        finally:
            stage.close()
        serial = board.info.serial_number
        from bench.procedures.measure import MeasurementMode, coil_tempcos_in_use, resolve_mode
        mode = resolve_mode(board.info, _mode_arg(args))
        tempcos = coil_tempcos_in_use(board) if mode is MeasurementMode.FEEDBACK else None
    _emit_verification(args, serial, verdict, rows, points, mode, tempcos)
    return EXIT_BOARD_FAILED if verdict is Verdict.FAIL else EXIT_OK


def _emit_verification(args: argparse.Namespace, serial: str, verdict: Verdict, rows: list[Any],
                       points: list[tuple[float, float]], mode: Any, tempcos: Any) -> None:
    from bench.station.station import banner
    failed = [r.name for r in rows if r.verdict.value == "FAIL"]
    data = {"serial_number": serial, "verdict": verdict.value, "failed_limits": failed, "mode": mode.value,
            **(tempcos.as_dict() if tempcos is not None else {}),
            "measurements": {r.name: {"value": r.value, "low": r.low, "high": r.high, "verdict": r.verdict.value}
                             for r in rows},
            "points": [{"angle_deg": a, "error_deg": e} for a, e in points]}
    human = "\n".join([f"{a:6.1f} deg: {e:+.3f}" for a, e in points] + ([tempcos.text()] if tempcos else [])
                      + [banner(verdict, serial, failed)])
    emit(args, human, data)


def _regenerate_reports(store: ResultsStore, runs: list[dict[str, Any]], directory: Path, quiet: bool) -> int:
    """Write the per-board report of every run whose report is missing in ``directory``; returns how many."""
    from bench.reports.report import board_report, outcome_from_row, report_stem
    missing = [row for row in runs
               if not (directory / f"{report_stem(row['board_serial'], row['run_uuid'])}.html").exists()]
    bar = ProgressBar("board reports", quiet=quiet)
    for k, row in enumerate(missing):
        bar(k, len(missing), row["board_serial"])
        board_report(outcome_from_row(row, store.capture_csv(row["id"])), directory)
    bar(len(missing), len(missing))
    return len(missing)


def _distribution_lines(parameters: dict[str, dict[str, Any]]) -> list[str]:
    """Each measurement's distribution under one header (nothing without measurements)."""
    from bench.reports.report import cpk_text
    if not parameters:
        return []
    lines = [f"  {'measurement':26s} {'mean':>10s} {'std':>9s} {'LSL':>7s} {'USL':>7s} {'MARG':>4s} {'FAIL':>4s}  Cpk"]
    for name, p in parameters.items():
        lsl = "" if p["low"] is None else f"{p['low']:g}"
        usl = "" if p["high"] is None else f"{p['high']:g}"
        lines.append(f"  {name:26s} {p['mean']:10.5g} {p['std']:9.3g} {lsl:>7s} {usl:>7s} {p['marginal']:4d} "
                     f"{p['failed']:4d}  {cpk_text(p).replace('&lt;', '<')}")
    return lines


def _results_lines(runs: list[dict[str, Any]], summary: dict[str, Any], wrote: list[str],
                   limit: int | None = None) -> list[str]:
    """``results``' human output: a header row, a line per run, the yield, each measurement's
    distribution under its own header, and what the output flags wrote."""
    order = f"(the latest {limit} that match, newest first)" if limit else "(oldest first; --limit N: the latest N)"
    lines = [f"{'run':>5s} {'serial':16s} {'verdict':8s} {'finished (UTC)':29s} failed limits  {order}"]
    lines += [f"{r['id']:5d} {r['board_serial']:16s} {r['verdict']:8s} {r['finished_utc']:29s} "
              f"{', '.join(r['failed_limits'])}" for r in runs]
    y, fpy = summary["yield"], summary["first_pass_yield"]
    counts = ", ".join(f"{n} {v}" for v, n in summary["by_verdict"].items() if n)
    lines.append(f"{summary['runs']} runs ({counts or 'none'}), yield {'-' if y is None else f'{y:.1%}'} of "
                 f"{summary['judged']} judged, first-pass yield {'-' if fpy is None else f'{fpy:.1%}'} of "
                 f"{summary['boards']} boards")
    lines += _distribution_lines(summary["parameters"])
    lines += wrote or ["wrote nothing (--csv FILE, --report FILE and --board-reports DIR write files)"]
    return lines


def _check_results_args(args: argparse.Namespace) -> str:
    """--limit and the output paths, checked before the database is opened; the database's URL."""
    from bench.common.output import check_distinct, check_output, check_output_dir
    if args.limit is not None and not 1 <= args.limit <= MAX_DB_INTEGER:
        raise UsageError(f"--limit {args.limit}: must be 1 or more" if args.limit < 1 else
                         f"--limit {args.limit}: at most {MAX_DB_INTEGER} (the largest whole number a results "
                         f"database holds)")
    for flag, path in (("--csv", args.csv), ("--report", args.report)):
        if path:
            check_output(path, flag)
    if args.board_reports:  # a folder (or one to create): a file there is refused as --board-reports, exit 2
        check_output_dir(args.board_reports, "--board-reports")
    db_url: str = args.db or DEFAULT_DB_URL
    check_distinct([("--csv", args.csv), ("--report", args.report)], [("--db", sqlite_file(db_url))])
    return db_url


def _in_progress(store: ResultsStore, args: argparse.Namespace) -> list[dict[str, Any]]:
    """The runs still in progress that match --serial (none when --verdict asks for a verdict)."""
    return [r for r in store.in_progress(station=args.station_id)
            if not args.verdict and (not args.serial or r["board_serial"] == args.serial)]


def cmd_results(args: argparse.Namespace) -> int:
    from bench.common.output import write_atomic
    from bench.station.results import runs_to_csv, summarise
    db_url = _check_results_args(args)
    store = _store(db_url, must_exist=True)  # a typo must not become an empty database
    wrote: list[str] = []
    files: dict[str, Any] = {}
    try:
        runs = store.runs(serial=args.serial, verdict=args.verdict, station=args.station_id, limit=args.limit)
        pending = _in_progress(store, args)
        if args.csv:
            write_atomic(Path(args.csv), runs_to_csv(runs), "--csv")
            files["csv"] = args.csv
            wrote.append(f"wrote {args.csv}: {len(runs)} runs, one row each (--csv)")
        summary = summarise(runs)
        if args.report:
            from bench.reports.report import station_report
            from bench.station.results import redact_url
            station_report(summary, runs, Path(args.report), source=redact_url(db_url),
                           progress=ProgressBar("report: charts", quiet=args.json))
            files["report"] = args.report
            wrote.append(f"wrote {args.report}: the station report of {len(runs)} runs (--report)")
        if args.board_reports:
            count = _regenerate_reports(store, runs, Path(args.board_reports), args.json)
            files["board_reports"] = {"dir": args.board_reports, "written": count}
            wrote.append(f"wrote {count} board reports into {args.board_reports} ({len(runs) - count} were there "
                         f"already) (--board-reports)")
    finally:
        store.close()
    data = {"runs": runs, "summary": summary, "files": files, "in_progress": pending}
    lines = _results_lines(runs, summary, wrote, args.limit)
    lines[1 + len(runs):1 + len(runs)] = [  # read, never written: the next calibrate at that fixture closes a stale one
        f"{'-':>5s} {r['board_serial'] or '?':16s} in progress{' (stale)' if r['stale'] else ''} since "
        f"{r['started_utc']} (fixture {r['fixture']}, PID {r['pid']} on {r['host']}, last heartbeat "
        f"{r['heartbeat_utc']})" for r in pending]
    emit(args, "\n".join(lines), data)
    return EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("calibrate", parents=[common], help="the station procedure: calibrate boards, PASS/FAIL")
    p.add_argument("--stage", help="mock, manual, grbl:PORT or labgrid (the --lg-env target's turntable)")
    stage_flags(p)
    p.add_argument("--stage-settle", type=float, default=0.0, help="seconds of mechanical settling after each move")
    p.add_argument("--fixture", action="append", metavar="PORT=STAGE", help="a fixture; repeat for several")
    p.add_argument("--station", metavar="FILE", help="station TOML: fixtures, limits, database")
    p.add_argument("--limits", metavar="FILE", help="limits TOML (default: the shipped default limits)")
    p.add_argument("--db", metavar="URL", help=f"results database (default {DEFAULT_DB_URL})")
    p.add_argument("--station-id", help="recorded with each result")
    p.add_argument("--operator", help="recorded with each result")
    p.add_argument("--boards", type=int, default=1, help="boards per fixture, one after another ({n} in a port "
                                                          "string is the board's number)")
    p.add_argument("--steps", type=int, default=36, help="turntable steps of the capture (default 36)")
    add_capture_flag(p)
    p.add_argument("--out", default="compass-reports", help="folder for the reports (default compass-reports)")
    p.add_argument("--replug-wait", type=float, default=60.0,
                   help="seconds to wait for an unplugged fixture to come back (0: give it up at once)")
    p.add_argument("--power", metavar="SPEC",
                   help="the board's power switch: a board that stops answering is power-cycled and run on, and the "
                        "calibration is checked after a power cycle; mock (the in-process simulated board) or "
                        "mock-control:HOST:PORT (a simulator process); per fixture: power = \"SPEC\" in --station")
    p.add_argument("--power-off", type=float, default=1.0, metavar="S",
                   help="seconds a power cycle keeps the board off (default 1)")
    p.add_argument("--deadline", type=float, metavar="S",
                   help="longest one board's run may take before it is ended as ERROR (default 900, or deadline_s "
                        "in --station)")
    p.add_argument("--coil-tempco", metavar="X,Y[,Z]",
                   help="each compensation coil's own field-factor tempco in %%/K, one per axis (an earlier chamber "
                        "run's): the capture converts with them and the record written carries them (format 3)")
    p.add_argument("--chamber", metavar="SPEC", help="measure each coil's tempco in a chamber run before the capture "
                   "(the board on the stage at 45 and 225 deg, -40..+85 degC, back at 25), as --coil-tempco; "
                   + CHAMBER_HELP.removeprefix("the climatic chamber the board sits in: "))
    add_open_loop_flag(p)
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("verify", parents=[common], help="verify a calibrated board at 8 reference angles")
    p.add_argument("--stage", help="mock, manual, grbl:PORT or labgrid (the --lg-env target's turntable)")
    stage_flags(p)
    p.add_argument("--limits", metavar="FILE", help="limits TOML (default: the shipped default limits)")
    add_open_loop_flag(p)
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("results", parents=[offline_options()],
                       help="list, filter, export and summarise station results")
    p.add_argument("--db", metavar="URL", help=f"results database (default {DEFAULT_DB_URL})")
    p.add_argument("--serial", help="only this board")
    p.add_argument("--verdict", choices=tuple(v.value for v in Verdict), help="only runs with this verdict")
    p.add_argument("--station-id", metavar="ID", help="only runs of this station (its station_id)")
    p.add_argument("--limit", type=int, metavar="N", help="the latest N runs that match, newest first (default: "
                   "every run, oldest first)")
    p.add_argument("--csv", metavar="FILE", help="export the runs as CSV")
    p.add_argument("--report", metavar="FILE", help="write the station summary report (HTML)")
    p.add_argument("--board-reports", metavar="DIR", help="write the per-board report of every listed run that "
                   "has none in DIR (regenerated from the database)")
    p.set_defaults(func=cmd_results)


def station_setup(args: argparse.Namespace) -> tuple[list[Fixture], Limits, ResultsStore, dict[str, Any]]:
    """What a station starts from, read from its flags and station file as calibrate reads them: the
    fixtures, the limits, the results store and the run settings (``station serve`` uses it)."""
    fixtures, station = _fixtures(args)
    limits = _limits(args.limits or station.get("limits"))
    store = _store(args.db or station.get("db") or DEFAULT_DB_URL)
    return fixtures, limits, store, _settings_kw(args, station)
