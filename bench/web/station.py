"""The station page: every fixture's run live, its verdict in large letters, and the station's history.

The runs are :class:`bench.station.station.StationRun`, one thread per fixture, recorded in the results
database and reported exactly as ``calibrate`` does; the page only starts, watches and stops them.
Several browsers may watch; a fixture is controlled by one of them at a time (the one that took
it, until it lets go or closes its page).
"""

from __future__ import annotations

import math
import secrets
import threading
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.algorithms.direction import wrap_deg
from bench.station.limits import Limits
from bench.station.measurements import ALL as MEASUREMENTS
from bench.station.outcome import AbortSwitch, RunAborted
from bench.station.results import ResultsStore, summarise
from bench.web.server import ChangeFeed
from drivers import DEFAULT_TIMEOUT_S
from drivers.stage import Stage

# what an operator reads for each measurement the station judges (bench/station/measurements.py)
LABELS = {m.name: m.label for m in MEASUREMENTS}
HISTORY_POINTS = 200  # the control charts show the latest this many judged runs
CPK_MIN_N = 30  # below this a Cpk is shown with a warning: its own uncertainty is about +-0.4 at n = 10


def label(name: str) -> str:
    return LABELS.get(name, name.replace("_", " "))


def _num(value: float | None, unit: str = "") -> str:
    if value is None or not math.isfinite(value):
        return "no value"
    return f"{value:.4g} {unit}".strip()


def failure_words(name: str, m: dict[str, Any]) -> str:
    """One failed limit in words: what, its value, the limit it broke."""
    value, low, high, unit = m.get("value"), m.get("low"), m.get("high"), m.get("unit", "")
    what = f"{label(name)} {_num(value, unit)}"
    if value is None or not math.isfinite(value):
        return f"{label(name)}: no valid value"
    if low is not None and value < low:
        return f"{what}, below its lower limit {_num(low, unit)}"
    if high is not None and value > high:
        return f"{what}, above its upper limit {_num(high, unit)}"
    return f"{what}, outside its limits"


@dataclass
class FixtureState:
    """One fixture as the page shows it (all fields go to the browser as JSON)."""

    name: str
    port: str
    stage: str
    mounting_deg: float = 0.0
    controller: str = ""  # the browser (client id) that controls the fixture, "" for none
    operator: str = ""
    state: str = "idle"  # idle, running, done (a verdict), refused (no run started)
    boards: int = 0  # boards started at this fixture ({n} in its port)
    serial: str = ""
    step: str = ""
    step_index: int = 0
    done: int = 0
    total: int = 0
    note: str = ""
    prompt: str = ""  # a manual stage waiting for the operator
    raw: list[list[float]] = field(default_factory=list)
    corrected: list[list[float]] = field(default_factory=list)
    strength: float | None = None
    verify: list[list[float]] = field(default_factory=list)
    verdict: str = ""
    failed: list[str] = field(default_factory=list)  # the failed limits in words
    failed_step: str = ""
    error: str = ""
    calibration_state: str = ""
    run_id: int | None = None
    report: str = ""
    message: str = ""  # why a start was refused

    def public(self) -> dict[str, Any]:
        from bench.station.station import STEPS
        out = {k: v for k, v in self.__dict__.items() if not k.startswith("_")}
        out["steps"] = list(STEPS)
        out["port"] = _display_port(self.port)
        return out


def _display_port(port: str) -> str:
    return port.split("?", 1)[0] + ("?..." if "?" in port else "")


class WebManualStage:
    """The fixture turned by the operator when the page asks: the page's button confirms each angle.

    A drivers.stage.Stage reporting no position, with nothing to stop (it moves only when the page asks)."""

    supports_tilt = False
    reports_position_in_motion = False
    has_work_offset = False
    connected = True
    moving = False
    position_deg: float | None = None

    def __init__(self, station: StationApp, fixture: FixtureState, abort: AbortSwitch) -> None:
        self.station, self.fixture, self.abort = station, fixture, abort
        self.position: float | None = None
        self.turned = threading.Event()

    def move_to(self, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> None:
        if self.position is not None and abs(float(wrap_deg(heading_deg - self.position))) < 1e-9:
            return
        self.turned.clear()
        self.station.update(self.fixture, prompt=f"turn the fixture to {heading_deg % 360:.1f} deg, then press "
                                                 f"Turned")
        while not self.turned.wait(0.1):
            if self.abort.requested.is_set():
                self.station.update(self.fixture, prompt="")
                raise RunAborted("stopped by the operator")
        self.position = heading_deg
        self.station.update(self.fixture, prompt="")

    def connect(self) -> None:
        pass

    def travel_window(self) -> None:
        return None

    def stop(self) -> None:
        pass  # the operator turns the fixture only when the page asks

    def close(self) -> None:
        pass


class Refused(Exception):
    """A request the page made that cannot be done now (HTTP 409 with this text)."""


class StationApp:
    """The station's fixtures, their runs and the history; the web routes call its methods."""

    def __init__(self, fixtures: list[Any], limits: Limits, store: ResultsStore, out_dir: Path,
                 settings_kw: dict[str, Any], open_board: Any, open_stage: Any,
                 timeout_s: float = DEFAULT_TIMEOUT_S, announce: Callable[[str], None] | None = None) -> None:
        self.fixtures = {f.name: FixtureState(f.name, f.port, f.stage, f.mounting_deg) for f in fixtures}
        self.limits, self.store, self.out_dir = limits, store, out_dir
        self.settings_kw = settings_kw
        self.station_id = str(settings_kw.get("station_id", "station"))
        self._open_board, self._open_stage, self.timeout_s = open_board, open_stage, timeout_s
        self.announce = announce  # told of each recorded run, in a line (station serve: the terminal)
        self.feed = ChangeFeed()
        self._lock = threading.RLock()
        self._threads: dict[str, threading.Thread] = {}
        self._aborts: dict[str, AbortSwitch] = {}
        self._stages: dict[str, WebManualStage] = {}
        self.stopping = False  # Ctrl-C on the server: no new boards
        for fx in self.fixtures.values():
            self._publish(fx)
        self.refresh_history()

    # --- state -----------------------------------------------------------------------------------
    def _publish(self, fx: FixtureState) -> None:
        self.feed.put(f"fixture:{fx.name}", fx.public())

    def update(self, fx: FixtureState, **changes: Any) -> None:
        with self._lock:
            for key, value in changes.items():
                setattr(fx, key, value)
            self._publish(fx)

    def fixture(self, name: str) -> FixtureState:
        fx = self.fixtures.get(name)
        if fx is None:
            raise KeyError(name)
        return fx

    def state(self) -> dict[str, Any]:
        with self._lock:
            return {"station_id": self.station_id, "limits_version": self.limits.version,
                    "fixtures": [fx.public() for fx in self.fixtures.values()], "history": self.history}

    # --- control ---------------------------------------------------------------------------------
    def claim(self, name: str, client: str, operator: str) -> None:
        with self._lock:
            fx = self.fixture(name)
            if fx.controller and fx.controller != client:
                raise Refused(f"fixture {name} is controlled by {fx.operator or 'another browser'}")
            self.update(fx, controller=client, operator=operator.strip()[:60])

    def release(self, name: str, client: str) -> None:
        with self._lock:
            fx = self.fixture(name)
            self._check_control(fx, client)
            self.update(fx, controller="", operator="" if fx.state != "running" else fx.operator)

    def release_all(self, client: str) -> None:
        """A browser that closed its page lets go of its fixtures (their runs go on)."""
        with self._lock:
            for fx in self.fixtures.values():
                if fx.controller == client:
                    self.update(fx, controller="")

    def _check_control(self, fx: FixtureState, client: str) -> None:
        if not client or fx.controller != client:
            who = f"{fx.operator or 'another browser'}" if fx.controller else "nobody: take it first"
            raise Refused(f"fixture {fx.name} is controlled by {who}")

    def start(self, name: str, client: str, serial: str, operator: str = "") -> None:
        serial = serial.strip()
        if len(serial) > 64 or not serial.isprintable():
            raise Refused("the serial number is at most 64 printable characters")
        with self._lock:
            fx = self.fixture(name)
            if self.stopping:
                raise Refused("the station is stopping: no new boards")
            if not fx.controller and client:
                self.claim(name, client, operator)
            self._check_control(fx, client)
            if fx.state == "running":
                raise Refused(f"fixture {name} is running board {fx.serial}")
            if "{serial}" in fx.port and not serial:
                raise Refused(f"fixture {name}: scan or type the board's serial number first")
            abort = AbortSwitch()
            self._aborts[name] = abort
            self.update(fx, state="running", boards=fx.boards + 1, serial=serial, step="identify", step_index=0,
                        done=0, total=0, note="", prompt="", raw=[], corrected=[], strength=None, verify=[],
                        verdict="", failed=[], failed_step="", error="", calibration_state="", run_id=None,
                        report="", message="")
            thread = threading.Thread(target=self._run, args=(fx, serial, abort), name=f"fixture-{name}", daemon=True)
            self._threads[name] = thread
            thread.start()

    def abort(self, name: str, client: str) -> None:
        with self._lock:
            fx = self.fixture(name)
            self._check_control(fx, client)
            if fx.state != "running":
                raise Refused(f"fixture {name} is not running")
            self._aborts[name].request()
            self.update(fx, note="stopping at the next step")

    def turned(self, name: str, client: str) -> None:
        with self._lock:
            fx = self.fixture(name)
            self._check_control(fx, client)
            stage = self._stages.get(name)
            if stage is None or not fx.prompt:
                raise Refused(f"fixture {name} is not waiting for a turn")
            stage.turned.set()

    # --- stopping the station (Ctrl-C on station serve) --------------------------------------------
    def running(self) -> list[str]:
        """The fixtures whose run has not been recorded yet."""
        return [name for name, thread in self._threads.items() if thread.is_alive()]

    def begin_stop(self) -> list[str]:
        """No new boards; each running board stops at its next step and is recorded (ABORTED), its verdict
        pushed to every page as it is recorded. Returns the fixtures still running."""
        with self._lock:
            if self.stopping:  # asked again (the server's own shutdown after a Ctrl-C): already under way
                return self.running()
            self.stopping = True
            running = self.running()
            for name in running:
                self._aborts[name].request()
                self.update(self.fixtures[name], note="the station is stopping: this run ends at its next step")
            self.feed.put("station", {"state": "stopping", "running": running})
        return running

    def stop_now(self) -> list[str]:
        """A second Ctrl-C: each running board's step is interrupted at once (as Ctrl-C interrupts a
        step of `calibrate`), unless the run is being finished (restored, reported, recorded), which
        nothing interrupts. Returns the fixtures interrupted."""
        import ctypes
        interrupted = []
        for name in self.running():
            thread, abort = self._threads[name], self._aborts[name]
            with abort.finishing_held() as finishing:
                if finishing or thread.ident is None:
                    continue
                ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread.ident),
                                                           ctypes.py_object(KeyboardInterrupt))
                interrupted.append(name)
        return interrupted

    def wait_runs(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for every running board to be recorded; True when none runs."""
        import time
        deadline = time.monotonic() + timeout_s
        while self.running() and time.monotonic() < deadline:  # polled, not joined: a Ctrl-C inside
            time.sleep(0.02)  # Thread.join can leave a live thread marked stopped (CPython bpo-45274)
        return not self.running()

    def finish_stop(self) -> None:
        """Every page told the station stopped (after the last verdicts), and the event streams ended."""
        with self._lock:
            if self.feed.closed:
                return
            self.feed.put("station", {"state": "stopped", "running": self.running()})
            self.feed.close()

    def shutdown(self, wait_s: float = 30.0) -> None:
        """Every running board stopped (recorded ABORTED) before the server goes."""
        self.begin_stop()
        self.wait_runs(wait_s)
        self.finish_stop()

    # --- a run -----------------------------------------------------------------------------------
    def _port_for(self, fx: FixtureState, serial: str) -> str:
        return fx.port.replace("{n}", str(fx.boards)).replace("{serial}", urllib.parse.quote(serial, safe=""))

    def _run(self, fx: FixtureState, serial: str, abort: AbortSwitch) -> None:
        from drivers import CompassError, StageFault

        port = self._port_for(fx, serial)
        try:
            board = self._open_board(port, timeout_s=self.timeout_s)
        except CompassError as exc:
            self.update(fx, state="refused", message=f"the board did not answer: {exc}", step="")
            return
        try:
            if serial and board.info.serial_number != serial:
                self.update(fx, state="refused", step="", message=f"the board in fixture {fx.name} says it is "
                            f"{board.info.serial_number}, the label scanned says {serial}: check which board this "
                            f"is; nothing was run")
                return
            try:
                stage = self._stage(fx, board, abort)
            except (StageFault, ValueError) as exc:
                self.update(fx, state="refused", step="", message=f"the stage did not open: {exc}")
                return
            try:
                self._calibrate(fx, board, stage, abort)
            finally:
                try:
                    stage.close()
                except Exception:  # the run is recorded; a stage that will not close is not a second verdict
                    pass
        except KeyboardInterrupt:  # stop_now's interrupt after the run was recorded: nothing left to stop
            pass
        except Exception as exc:  # never a silent thread: the page says what happened
            if fx.state == "running":
                self.update(fx, state="refused", step="", message=f"internal error: {type(exc).__name__}: {exc}")
        finally:
            self._stages.pop(fx.name, None)
            board.close()

    def _stage(self, fx: FixtureState, board: Any, abort: AbortSwitch) -> Stage:
        if fx.stage == "manual":
            stage = WebManualStage(self, fx, abort)
            self._stages[fx.name] = stage
            return stage  # mypy holds WebManualStage to the Stage contract here
        opened: Stage = self._open_stage(fx.stage, board)
        return opened

    def _calibrate(self, fx: FixtureState, board: Any, stage: Any, abort: AbortSwitch) -> None:
        from bench.reports.report import board_report
        from bench.station.station import STEPS, BoardOutcome, StationRun, StationSettings

        settings = StationSettings(fixture=fx.name, mounting_deg=fx.mounting_deg,
                                   **{**self.settings_kw, "operator": fx.operator or self.settings_kw.get("operator",
                                                                                                          "")})
        holder: list[StationRun] = []

        def progress(step: str, done: int, total: int, note: str) -> None:
            changes: dict[str, Any] = {"step": step, "step_index": STEPS.index(step) if step in STEPS else 0,
                                       "done": done, "total": total, "note": note}
            run = holder[0] if holder else None
            capture = run.outcome.capture if run is not None else None
            if step == "capture" and capture is not None and len(capture):
                changes["raw"] = np.round(capture.field_array()[:, :2], 4).tolist()
            if step == "verify" and run is not None:
                changes["verify"] = [[a, e] for a, e in run.outcome.verify]
            if step in ("write", "verify") and run is not None and run.outcome.corrected is not None:
                changes["corrected"] = np.round(run.outcome.corrected, 4).tolist()
                changes["strength"] = run.outcome.field_strength
            self.update(fx, **changes)

        def finish(outcome: BoardOutcome) -> None:
            html_path, _ = board_report(outcome, self.out_dir)  # first: a run in the database has its report
            run_id = self.store.record(outcome.run)  # committed before the page says anything
            r = outcome.run
            rows = {m.name: {"value": m.value, "unit": m.unit, "low": m.low, "high": m.high} for m in r.measurements}
            raw = [] if outcome.raw is None else np.round(outcome.raw, 4).tolist()
            corrected = [] if outcome.corrected is None else np.round(outcome.corrected, 4).tolist()
            self.update(fx, state="done", verdict=r.verdict.value, failed_step=r.failed_step, error=r.error,
                        failed=[failure_words(n, rows.get(n, {})) for n in r.failed_limits],
                        calibration_state=r.calibration_state.value, run_id=run_id, report=html_path.name,
                        serial=r.board_serial, raw=raw or fx.raw, corrected=corrected, strength=outcome.field_strength,
                        verify=[[a, e] for a, e in r.verify], prompt="", step="", note="")
            if self.announce is not None:
                self.announce(f"fixture {fx.name}: board {r.board_serial or fx.serial or '?'} {r.verdict.value}, "
                              f"recorded as run {run_id}")
            self.refresh_history()

        from bench.reports.report import mark_reports_aborted
        from bench.station.liverun import LiveRun, reconcile
        say = self.announce or (lambda text: None)
        # a run killed here before is closed first, and its report, if it got that far, says so too
        mark_reports_aborted(self.out_dir, reconcile(self.store, settings.station_id, fx.name, board, say))
        live = LiveRun(self.store, say)
        run = StationRun(board, stage, self.limits, settings, progress=progress, abort=abort, live=live)
        holder.append(run)
        try:
            run.run(finish)
        except KeyboardInterrupt:  # stop_now's interrupt landed as the run began to finish: finish it, whole
            if fx.state == "running":
                run.finish(finish)
        finally:
            live.close()

    # --- history ---------------------------------------------------------------------------------
    def refresh_history(self) -> None:
        rows = self.store.runs(station=self.station_id)
        with self._lock:
            self.history = history(rows)
            self.feed.put("history", self.history)


def _histogram(values: list[float], low: float | None, high: float | None, bins: int = 12) -> dict[str, Any]:
    """Bins over the values and the limits, so the limits are always on the chart."""
    edges_of = [v for v in (*values, low, high) if v is not None and math.isfinite(v)]
    lo, hi = min(edges_of), max(edges_of)
    if hi == lo:
        lo, hi = lo - 0.5 * (abs(lo) or 1.0), hi + 0.5 * (abs(hi) or 1.0)
    span = hi - lo
    counts, edges = np.histogram(values, bins=bins, range=(lo - 0.05 * span, hi + 0.05 * span))
    return {"edges": [float(e) for e in edges], "counts": [int(c) for c in counts]}


def measurement_chart(name: str, entries: list[tuple[int, str, float]], p: dict[str, Any]) -> dict[str, Any]:
    """One measurement's control chart (individuals, mean +- 3 sigma), histogram, limits and Cpk with its n."""
    values = [v for _, _, v in entries]
    recent = entries[-HISTORY_POINTS:]
    mean, std = p["mean"], p["std"]
    unit = ""
    cpk, n = p["cpk"], p["n"]
    return {"name": name, "label": label(name), "unit": unit, "n": n, "mean": mean, "std": std,
            "low": p["low"], "high": p["high"], "cpk": cpk,
            "cpk_warning": (f"n = {n}: too few runs for a trustworthy Cpk (at least {CPK_MIN_N})"
                            if cpk is not None and n < CPK_MIN_N else ""),
            "ucl": mean + 3 * std if std else None, "lcl": mean - 3 * std if std else None,
            "series": [{"id": i, "serial": s, "value": v} for i, s, v in recent],
            "histogram": _histogram(values, p["low"], p["high"])}


def history(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """What the page's history shows: yield, verdict counts, Pareto of failed limits, a chart per measurement."""
    summary = summarise(rows)
    judged = [r for r in rows if r["verdict"] in ("PASS", "MARGINAL", "FAIL")]
    pareto = sorted(summary["failures_by_limit"].items(), key=lambda kv: (-kv[1], kv[0]))
    total_failures = sum(n for _, n in pareto)
    cumulative, bars = 0, []
    for name, count in pareto:
        cumulative += count
        bars.append({"name": name, "label": label(name), "count": count, "cumulative_pct":
                     100.0 * cumulative / total_failures})
    charts = []
    for name, p in summary["parameters"].items():
        entries = [(r["id"], r["board_serial"], r["measurements"][name]["value"]) for r in judged
                   if name in r["measurements"] and r["measurements"][name]["value"] is not None
                   and r["measurements"][name]["verdict"] != "NOT_MEASURED"]
        chart = measurement_chart(name, entries, p)
        chart["unit"] = next((r["measurements"][name]["unit"] for r in reversed(judged) if name in r["measurements"]),
                             "")
        charts.append(chart)
    recent = [{"id": r["id"], "serial": r["board_serial"], "fixture": r["fixture"], "verdict": r["verdict"],
               "finished_utc": r["finished_utc"], "operator": r["operator"],
               "failed": [failure_words(n, r["measurements"].get(n, {})) for n in r["failed_limits"]]}
              for r in rows[-25:]][::-1]
    return {"runs": summary["runs"], "judged": summary["judged"], "passed": summary["passed"],
            "by_verdict": summary["by_verdict"], "yield": summary["yield"],
            "first_pass_yield": summary["first_pass_yield"], "boards": summary["boards"], "pareto": bars,
            "charts": charts, "recent": recent}


def new_client_id() -> str:
    return secrets.token_hex(8)
