"""OpenHTF integration: a plug for a compass board and the station's steps as OpenHTF phases.

An existing OpenHTF station calibrates a KMZ52 board with this tool's procedure and records through
its own output callbacks::

    import openhtf as htf
    from openhtf.output.callbacks import json_factory
    from openhtf.util import configuration
    from bench.station.limits import load_limits
    from bench.integrations.openhtf_plug import station_phases

    configuration.CONF.load(compass_port="/dev/ttyUSB0", compass_stage="grbl:/dev/ttyACM0")
    test = htf.Test(station_phases(load_limits()), test_name="kmz52-calibration")
    test.add_output_callbacks(json_factory.OutputToJSON("records/{dut_id}.{start_time_millis}.json"))
    test.execute()

Each OpenHTF phase calls the public phase method of :class:`bench.station.station.StationRun` of the same
name (identify, stage, self-test, offset, capture, fit, write, verify, judge), so the board sees the
very procedure of ``compass-bench calibrate``. Every measurement of the limits TOML is an OpenHTF
measurement of the phase that makes it, with a validator generated from its limit.

How the station's outcome model maps onto OpenHTF's:

- MARGINAL: OpenHTF (1.6.3) has a marginal band of its own: a measurement passes and is
  flagged ``marginal``, and so are its phase and the test record, whose outcome stays PASS. Each
  limit is an :class:`LimitValidator` (an ``InRange`` whose marginal bounds are the TOML's bands,
  judged by :meth:`bench.station.limits.Limit.judge` itself), so a station MARGINAL is an OpenHTF PASS with
  ``marginal: true``, never a FAIL and never silently a plain PASS.
- FAIL: the failing measurement fails its validator; where the station stops (after a failed
  self-test, at the fit), the phase ends FAIL_AND_CONTINUE and the later phases are SKIPped, so
  nothing is written into a board out of limits. A fit the fit refuses is a FAIL of the fit phase,
  its gate in the record's outcome details.
- ERROR: the station's fault (board, link, stage) is raised from the phase: OpenHTF's ERROR, with
  the exception's type and text in the outcome details.
- NOT_MEASURED (a board without a temperature sensor): the measurement is SKIPPED.
- ABORTED: OpenHTF's own abort (Ctrl-C).

A run that wrote a calibration and did not pass puts the board's earlier record back, as at the
station: in :func:`settle_phase` (the phase group's teardown, which also attaches the station's own run
record as ``compass_run.json``) or, without it, when the plug is torn down.

Needs the optional extra ``openhtf`` (``pip install 'kmz-compass-bench[openhtf]'``). Nothing else in
the tool imports this module, so the base install works without OpenHTF.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

try:
    import openhtf as htf
    from openhtf.util import configuration, units, validators
except ImportError as _exc:  # the extra is not installed: one clear line, not a bare ModuleNotFoundError
    raise ImportError(
        "bench.integrations.openhtf_plug needs OpenHTF: pip install 'kmz-compass-bench[openhtf]'"
    ) from _exc

from bench.algorithms.fit import FitRefused
from bench.common.progress import progress_event
from bench.procedures.measure import MeasurementMode
from bench.procedures.turn import CaptureKind
from bench.station.limits import Limit, Limits
from bench.station.measurements import BY_NAME, of_step
from bench.station.outcome import Judgement, RunAborted
from bench.station.results import MeasurementRow
from bench.station.station import STEPS, StationRun, StationSettings
from drivers import DEFAULT_TIMEOUT_S, CompassBoard

__all__ = ["PHASE_MEASUREMENTS", "CompassBoardPlug", "LimitValidator", "measurement", "settle_phase",
           "station_phases"]

CONF = configuration.CONF
CONF.declare("compass_port", default_value="",
             description="kmz-compass-bench: the board's port string (a serial port, i2c:BUS[:ADDR], mock://...)")
CONF.declare("compass_stage", default_value="mock",
             description="kmz-compass-bench: the turntable: mock, manual or grbl:PORT")
CONF.declare("compass_timeout_s", default_value=DEFAULT_TIMEOUT_S,
             description="kmz-compass-bench: reply timeout of the board")
CONF.declare("compass_station_id", default_value="station", description="kmz-compass-bench: recorded with each run")
CONF.declare("compass_operator", default_value="", description="kmz-compass-bench: recorded with each run")
CONF.declare("compass_fixture", default_value="1", description="kmz-compass-bench: the fixture's name")
CONF.declare("compass_capture_steps", default_value=36, description="kmz-compass-bench: turntable steps of the "
             "capture")
CONF.declare("compass_mounting_deg", default_value=0.0, description="kmz-compass-bench: the board's heading at "
             "turntable 0")
CONF.declare("compass_open_loop", default_value=False, description="kmz-compass-bench: measure open loop even "
             "where the board has compensation coils")

# the measurements each station step makes (bench/station/measurements.py), in the order of STEPS
PHASE_MEASUREMENTS: dict[str, tuple[str, ...]] = {step: tuple(m.name for m in of_step(step)) for step in STEPS}

_UNITS: dict[str, Any] = {"degC": units.DEGREE_CELSIUS, "A/m": units.AMPERE_PER_METRE, "%": units.PERCENT,
                          "deg": units.DEGREE_UNIT_OF_ANGLE, "": units.NONE}


def _unit(text: str) -> Any:
    """OpenHTF's unit descriptor for one of ours; a unit OpenHTF does not list (mV/V) keeps its symbol."""
    return _UNITS.get(text) or units.UnitDescriptor(text, None, text)


def _marginal_bounds(limit: Limit) -> tuple[float | None, float | None]:
    """OpenHTF's marginal bounds of a limit: low + marginal and high - marginal (None: no band there)."""
    if not limit.marginal:
        return None, None
    low = None if limit.low is None else limit.low + limit.marginal
    high = None if limit.high is None else limit.high - limit.marginal
    if low is not None and high is not None and low > high:  # bands that overlap: all of the range is marginal
        low = high = (low + high) / 2
    return low, high


class LimitValidator(validators.InRange):
    """One limit of the limits TOML as an OpenHTF range validator.

    Shown and exported as OpenHTF's ``InRange`` (minimum, maximum and the marginal bounds
    low + marginal and high - marginal), but judged by :meth:`Limit.judge`, so an OpenHTF pass,
    fail and marginal are the station's PASS, FAIL and MARGINAL exactly, edges and non-finite
    values included (OpenHTF's own InRange would pass +inf against a lower limit alone).
    """

    def __init__(self, limit: Limit) -> None:
        marginal_min, marginal_max = _marginal_bounds(limit)
        super().__init__(minimum=limit.low, maximum=limit.high, marginal_minimum=marginal_min,
                         marginal_maximum=marginal_max)
        self.limit = limit

    def _judge(self, value: Any) -> Judgement:
        try:
            return self.limit.judge(float(value))
        except (TypeError, ValueError):
            return Judgement.FAIL

    def __call__(self, value: Any) -> bool:
        return self._judge(value) is not Judgement.FAIL

    def is_marginal(self, value: Any) -> bool:
        return self._judge(value) is Judgement.MARGINAL

    def with_args(self, **_kwargs: Any) -> LimitValidator:
        return self  # nothing in a limit is templated


class FiniteValidator(validators.ValidatorBase):
    """A measurement the limits file gives no limit: it passes when it is a number, as at the station."""

    def __call__(self, value: Any) -> bool:
        try:
            return math.isfinite(float(value))
        except (TypeError, ValueError):
            return False

    def __str__(self) -> str:
        return "x is finite (no limit in the limits file)"


def measurement(name: str, limits: Limits) -> Any:
    """The OpenHTF measurement of one station figure, its validator and units from ``limits``."""
    limit = limits.get(name)
    m = htf.Measurement(name).with_units(_unit(limit.unit if limit else BY_NAME[name].unit))
    if limit is None:
        return m.with_validator(FiniteValidator()).doc(f"{name} (limits {limits.version}: no limit)")
    band = f", marginal band {limit.marginal:g}" if limit.marginal else ""
    return m.with_validator(LimitValidator(limit)).doc(f"{name}: {limit.describe()}{band} (limits {limits.version})")


class CompassBoardPlug(htf.BasePlug):
    """A compass board on any port string this tool opens, its turntable, and its station run.

    Configured through OpenHTF's configuration: ``compass_port`` (required: a serial port,
    ``i2c:BUS[:ADDR]``, ``mock://...``), ``compass_stage`` (mock, manual, grbl:PORT) and the
    ``compass_*`` station settings. The board is opened when the plug is made (at the start of
    the test); :attr:`station` is the run the phases drive, made by the identify phase.
    """

    def __init__(self) -> None:
        from bench.station.ports import open_port  # the one opener of every port string the tool accepts
        from bench.station.stages import open_stage

        port = CONF.compass_port
        if not port:
            raise ValueError("CompassBoardPlug needs compass_port in the OpenHTF configuration (a serial port, "
                             "i2c:BUS[:ADDR] or mock://?profile=typical)")
        self.board: CompassBoard = open_port(str(port), timeout_s=float(CONF.compass_timeout_s))
        try:
            self.stage = open_stage(str(CONF.compass_stage), self.board, connect=False)
        except BaseException:
            self.board.close()
            raise
        self.station: StationRun | None = None
        self.stopped_in = ""  # the step the station stopped in after failed limits: later phases are skipped
        self.settled = False

    def settings(self) -> StationSettings:
        """The station settings of the configuration (the defaults are ``compass-bench calibrate``'s)."""
        return StationSettings(capture_steps=int(CONF.compass_capture_steps), station_id=str(CONF.compass_station_id),
                               operator=str(CONF.compass_operator), fixture=str(CONF.compass_fixture),
                               mounting_deg=float(CONF.compass_mounting_deg),
                               mode=MeasurementMode.OPEN_LOOP if CONF.compass_open_loop else None,
                               # step by step: a continuous capture completes the self-test's flip figures in
                               # the capture phase, which this plug's self-test phase would miss (issue 23)
                               capture=CaptureKind.STEPS)

    def begin(self, limits: Limits) -> StationRun:
        """A new station run of this board against ``limits`` (the ones the phases were made from)."""
        self.station = StationRun(self.board, self.stage, limits, self.settings(), progress=self._progress)
        self.stopped_in, self.settled = "", False
        return self.station

    def _progress(self, step: str, done: int, total: int, note: str) -> None:
        """Each step's progress into the test's log (and counted, for the kill harness: bench/common/progress.py)."""
        progress_event(step, note)
        self.logger.debug("%s %d/%d %s", step, done, total, note)

    def _method(self, step: str) -> Callable[[], None]:
        assert self.station is not None
        return dict(zip(STEPS, self.station.phases(), strict=True))[step]

    def run_step(self, test: Any, step: str) -> Any:
        """Run one station step and put what it measured into the OpenHTF phase; the PhaseResult."""
        station = self.station
        if station is None:
            raise RuntimeError(f"the {step} phase ran before the identify phase: use station_phases() in order")
        if self.stopped_in:
            test.logger.info("skipped: the station stopped after failed limits in %s", self.stopped_in)
            for name in PHASE_MEASUREMENTS[step]:
                _skip(test, name)
            return htf.PhaseResult.SKIP
        start = len(station.collect.rows)
        result = htf.PhaseResult.CONTINUE
        try:
            self._method(step)()
        except BaseException as exc:
            # OpenHTF aborts a test (Ctrl-C) by ending the phase's thread with a SystemExit of its own
            cause = RunAborted("OpenHTF aborted the test") if isinstance(exc, SystemExit) else exc
            if not station.fail(cause):  # the station's fault, or an abort: OpenHTF's ERROR or ABORTED
                self._record(test, step, station.collect.rows[start:])
                raise
            self.stopped_in = step  # the board is out of limits: the station stops here, nothing is written
            if isinstance(exc, FitRefused):
                test.test_record.add_outcome_details("FIT_REFUSED", f"{step}: {exc}")
            result = htf.PhaseResult.FAIL_AND_CONTINUE
        self._record(test, step, station.collect.rows[start:])
        return result

    @staticmethod
    def _record(test: Any, step: str, rows: list[MeasurementRow]) -> None:
        declared = PHASE_MEASUREMENTS[step]
        for row in rows:
            if row.name not in declared:  # a fit gate's figure: it is in the outcome details
                test.logger.info("%s: %s = %g (not an OpenHTF measurement of this phase)", step, row.name, row.value)
            elif row.verdict is Judgement.NOT_MEASURED:
                _skip(test, row.name)
            else:
                test.measurements[row.name] = row.value
        measured = {row.name for row in rows}
        for name in declared:  # an axis the board lacks, or what a failed self-test left unmeasured
            if name not in measured:
                _skip(test, name)

    def settle(self) -> dict[str, Any] | None:
        """What the board holds after the run, settled as at the station (a written calibration of a run
        that did not pass is put back); the station's run record, or None when no run began."""
        station = self.station
        if station is None:
            return None
        if not self.settled:
            self.settled = True
            station.finish()
        return station.run_record.as_dict()

    def tearDown(self) -> None:  # noqa: N802  (OpenHTF's name)
        try:
            self.settle()
        finally:
            try:
                self.stage.close()
            finally:
                self.board.close()


def _skip(test: Any, name: str) -> None:
    """A measurement the station did not make: SKIPPED (it does not fail the phase, and is not a pass)."""
    test.measurements.set_measurement_outcome_to_skipped(name)
    # OpenHTF 1.6.3 keeps the outcome it serialises in a cache that only validation refreshes: without
    # this the JSON record would say UNSET for a measurement whose phase took it as SKIPPED
    cached = getattr(getattr(test.measurements, "_measurements", {}).get(name), "_cached", None)
    if isinstance(cached, dict):
        cached["outcome"] = "SKIPPED"


def _phase(step: str, limits: Limits) -> Any:
    names = PHASE_MEASUREMENTS[step]

    def phase(test: Any, compass: CompassBoardPlug) -> Any:
        if step == "identify":
            compass.begin(limits)
        result = compass.run_step(test, step)
        if step == "identify":
            serial = compass.board.info.serial_number
            label = test.test_record.dut_id  # the label an operator scanned at a start prompt, if any
            if label and label != serial:  # as the station page: the wrong board is not calibrated
                raise ValueError(f"the label scanned says {label}, the board says it is {serial}: check which "
                                 f"board this is; nothing was calibrated")
            test.dut_id = serial
        elif step == "capture" and compass.station is not None and compass.station.outcome.capture is not None:
            test.attach("capture.csv", compass.station.run_record.capture_csv, mimetype="text/csv")
        elif step == "write" and compass.station is not None and compass.station.held is not None:
            test.attach("calibration.json", json.dumps(compass.station.held.to_json_dict()),
                        mimetype="application/json")
        return result

    phase.__name__ = step.replace("-", "_")
    phase.__doc__ = f"The station's {step} step (bench.station.station.StationRun)."
    return htf.measures(*[measurement(n, limits) for n in names])(htf.plug(compass=CompassBoardPlug)(phase))


def _describe(row: dict[str, Any]) -> str:
    low, high = row["low"], row["high"]
    return f"{'' if low is None else f'{low:g} <= '}x{'' if high is None else f' <= {high:g}'}"


def settle_phase() -> Any:
    """The teardown phase: settles what the board holds and attaches the station's own run record
    (``compass_run.json``: verdict, calibration state, every figure) to the OpenHTF record."""

    @htf.plug(compass=CompassBoardPlug)
    def settle(test: Any, compass: CompassBoardPlug) -> None:
        run = compass.settle()
        if run is None:
            return
        test.attach("compass_run.json", json.dumps(run), mimetype="application/json")
        # OpenHTF's JSON output flags a marginal phase and test, not which measurement: named here
        for row in run["measurements"]:
            if row["verdict"] == Judgement.MARGINAL.value:
                test.test_record.add_outcome_details(
                    "MARGINAL", f"{row['name']} = {row['value']:g} {row['unit']} is within the marginal band of its "
                                f"limit ({_describe(row)})".replace("  ", " "))

    return settle


def station_phases(limits: Limits, name: str = "compass_calibration") -> Any:
    """The station's steps as OpenHTF phases, in order, their measurements and validators from ``limits``,
    in a PhaseGroup whose teardown (:func:`settle_phase`) runs whatever happened in them."""
    return htf.PhaseGroup(main=[_phase(step, limits) for step in STEPS], teardown=[settle_phase()], name=name)
