"""The outcome model of a station run, owned in one place (issue 16).

Every run that started ends with exactly one :class:`Verdict`, the step it stopped in, and what
the board holds afterwards (:class:`CalibrationState`). The process exit code follows from the
verdicts (the worst one when several fixtures ran). Measurements carry a :class:`Judgement`, which
adds "not measured" (a board that cannot make the measurement) to pass/marginal/fail: a
measurement that was never made has not passed.

Ctrl-C is an operator's request to stop, not an exception in the middle of a board command:
:class:`AbortSwitch` turns SIGINT into a flag the procedure checks at each progress event, and
defers it while a run is being finished (calibration restored, record committed, report written,
verdict printed), so the database, the board and the report always agree.
"""

from __future__ import annotations

import contextlib
import enum
import signal
import sys
import threading
from collections.abc import Iterable, Iterator
from typing import Any

from drivers.errors import ExitCode


class Verdict(enum.Enum):
    """The verdict of one run of the station on one board."""

    PASS = "PASS"
    MARGINAL = "MARGINAL"  # passes, but within the marginal band of a limit
    FAIL = "FAIL"  # the board is out of limits
    ERROR = "ERROR"  # the station, the stage or the link failed: says nothing about the board
    ABORTED = "ABORTED"  # the operator stopped the run

    @property
    def judged(self) -> bool:
        """True when the verdict is about the board (it counts in the yield)."""
        return self in (Verdict.PASS, Verdict.MARGINAL, Verdict.FAIL)

    @property
    def passed(self) -> bool:
        return self in (Verdict.PASS, Verdict.MARGINAL)


class Judgement(enum.Enum):
    """The verdict of one measurement against its limit."""

    PASS = "PASS"
    MARGINAL = "MARGINAL"
    FAIL = "FAIL"
    NOT_MEASURED = "NOT_MEASURED"  # the board cannot make it (e.g. no temperature sensor): not a pass


class CalibrationState(enum.Enum):
    """What the board holds after the run."""

    OLD = "old"  # the record it had before the run, untouched
    NEW = "new"  # the record this run wrote, read back identical
    NONE = "none"  # no record: it had none and none was written, or the new one was erased again
    RESTORED = "restored"  # this run wrote a record, then put the earlier one back (failed or stopped run)
    UNKNOWN = "unknown"  # the link failed during the write and the board could not be asked


# Exit codes of a station command once a run has started (the README's table).
EXIT_PASS = ExitCode.OK  # PASS or MARGINAL
EXIT_FAIL = ExitCode.FAIL  # a board out of limits
EXIT_ERROR = ExitCode.ERROR  # the station, stage or link failed after a run started
EXIT_ABORTED = ExitCode.ABORTED  # the operator pressed Ctrl-C

_EXIT = {Verdict.PASS: EXIT_PASS, Verdict.MARGINAL: EXIT_PASS, Verdict.FAIL: EXIT_FAIL,
         Verdict.ERROR: EXIT_ERROR, Verdict.ABORTED: EXIT_ABORTED}
_RANK = {Verdict.PASS: 0, Verdict.MARGINAL: 1, Verdict.FAIL: 2, Verdict.ERROR: 3, Verdict.ABORTED: 4}


def exit_code(verdict: Verdict) -> int:
    return _EXIT[verdict]


def worst(verdicts: Iterable[Verdict]) -> Verdict | None:
    """The worst of several verdicts (ABORTED > ERROR > FAIL > MARGINAL > PASS); None for none."""
    out: Verdict | None = None
    for v in verdicts:
        if out is None or _RANK[v] > _RANK[out]:
            out = v
    return out


def worst_exit_code(verdicts: Iterable[Verdict]) -> int:
    w = worst(verdicts)
    return EXIT_PASS if w is None else exit_code(w)


def run_verdict(judgements: Iterable[Judgement]) -> Verdict:
    """PASS, MARGINAL or FAIL from the measurements of a run that completed."""
    js = list(judgements)
    if any(j is Judgement.FAIL for j in js):
        return Verdict.FAIL
    if any(j is Judgement.MARGINAL for j in js):
        return Verdict.MARGINAL
    return Verdict.PASS


class RunAborted(Exception):
    """The operator asked the run to stop; raised at the next progress event."""


class AbortSwitch:
    """Ctrl-C as a request: the first sets :attr:`requested`; a second one raises KeyboardInterrupt,
    except inside :meth:`deferred` (a run being finished), where it waits for the end of the block.

    Shared by all fixture threads; :meth:`install` must run in the main thread.
    """

    def __init__(self) -> None:
        self.requested = threading.Event()
        self._deferred = 0
        self._pending = False
        self._lock = threading.Lock()
        self._previous: Any = None

    def _handler(self, signum: int, frame: object) -> None:
        if not self.requested.is_set():
            self.requested.set()
            what = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
            print(f"\ncompass-bench: {what}: stopping: a run still measuring ends at its next step and is recorded "
                  f"as ABORTED; a run already being recorded keeps its verdict; each is printed as recorded "
                  f"({what} again to stop at once)", file=sys.stderr, flush=True)
            return
        with self._lock:
            if self._deferred:
                self._pending = True
                return
        raise KeyboardInterrupt

    def request(self) -> None:
        self.requested.set()

    def check(self) -> None:
        if self.requested.is_set():
            raise RunAborted("stopped by the operator")

    @contextlib.contextmanager
    def finishing_held(self) -> Iterator[bool]:
        """Whether a run is being finished (inside :meth:`deferred`), with no run entering or leaving
        that block until the caller's block ends."""
        with self._lock:
            yield self._deferred > 0

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        with self._lock:
            self._deferred += 1
        try:
            yield
        finally:
            with self._lock:
                self._deferred -= 1
                pending = self._pending and not self._deferred
                self._pending = False if pending else self._pending
            if pending:
                raise KeyboardInterrupt

    def install(self) -> AbortSwitch:
        """Ctrl-C and SIGTERM (a service manager's stop, a kill) both ask the run to stop."""
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self._handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def uninstall(self) -> None:
        if self._previous is not None and threading.current_thread() is threading.main_thread():
            for sig, previous in self._previous.items():
                signal.signal(sig, previous)
            self._previous = None

    def __enter__(self) -> AbortSwitch:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.uninstall()
