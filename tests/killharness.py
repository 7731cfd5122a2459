"""The kill harness: run a compass-bench command in a child process and stop it at its N-th progress
event (bench/common/progress.py: COMPASS_KILL_AT_EVENT, COMPASS_KILL_SIGNAL, COMPASS_PROGRESS_TRACE).

The child is a new interpreter (``python -m bench.cli``), or with ``forked=True`` a fork of the test
process: the command line is imported already, so no interpreter start or import is paid per run (about
a second each); the child still gets the real signal at the event, and exits with its own code.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path


def run_command(argv: Sequence[str], env: dict[str, str] | None = None, timeout_s: float = 300.0,
                forked: bool = False, cwd: str | os.PathLike[str] | None = None) -> subprocess.CompletedProcess[str]:
    if forked:
        return run_forked(argv, env, timeout_s, cwd)
    return subprocess.run([sys.executable, "-m", "bench.cli", *argv], capture_output=True, text=True,
                          timeout=timeout_s, env={**os.environ, **(env or {})}, cwd=cwd)


def run_forked(argv: Sequence[str], env: dict[str, str] | None = None, timeout_s: float = 300.0,
               cwd: str | os.PathLike[str] | None = None) -> subprocess.CompletedProcess[str]:
    """compass-bench ``argv`` in a forked child with ``env`` added to its environment: its stdout and stderr
    (files, not pipes), and its exit code as subprocess gives it (-N when signal N ended it)."""
    with tempfile.TemporaryDirectory(prefix="compass-fork-") as work:
        out_path, err_path = Path(work, "out"), Path(work, "err")
        pid = os.fork()
        if pid == 0:  # the child: never returns into the test
            _child(argv, env or {}, cwd, out_path, err_path)
        deadline = time.monotonic() + timeout_s
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if time.monotonic() > deadline:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                raise subprocess.TimeoutExpired(list(argv), timeout_s)
            time.sleep(0.01)
        return subprocess.CompletedProcess(list(argv), os.waitstatus_to_exitcode(status),
                                           out_path.read_text(encoding="utf-8", errors="replace"),
                                           err_path.read_text(encoding="utf-8", errors="replace"))


def _child(argv: Sequence[str], env: dict[str, str], cwd: str | os.PathLike[str] | None, out_path: Path,
           err_path: Path) -> None:
    code = 70  # EX_SOFTWARE: the harness itself failed in the child
    try:
        out = open(out_path, "w", encoding="utf-8")  # noqa: SIM115 - the child's own stdout, flushed at its end
        err = open(err_path, "w", encoding="utf-8")  # noqa: SIM115
        os.dup2(out.fileno(), 1)  # what writes to the descriptors lands there too, never in the test's capture
        os.dup2(err.fileno(), 2)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        sys.stdout, sys.stderr = out, err
        signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C is KeyboardInterrupt, as in a shell
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        from bench.common import progress
        progress._events = 0  # this process's events count from 1, as a new one's would
        for key in ("COMPASS_KILL_AT_EVENT", "COMPASS_KILL_SIGNAL", "COMPASS_PROGRESS_TRACE", "COMPASS_PORT"):
            os.environ.pop(key, None)
        os.environ.update(env)
        if cwd is not None:
            os.chdir(cwd)
        from bench.cli import main
        code = int(main(list(argv)))
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except KeyboardInterrupt:  # uncaught, an interpreter ends itself by SIGINT: so does the child
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
    except BaseException:  # noqa: BLE001 - shown as a new interpreter would show it
        import traceback
        traceback.print_exc()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)


def count_events(argv: Sequence[str], forked: bool = False, cwd: str | os.PathLike[str] | None = None) -> int:
    """How many progress events the command has when it runs to the end (it does run: side effects).

    With ``forked=True`` (the runs to be killed are forks of this process) it runs here, in process, so that
    what the command imports is imported once, before the forks, and none of them imports it again.
    """
    if not forked:
        stderr = run_command(argv, {"COMPASS_PROGRESS_TRACE": "1"}, cwd=cwd).stderr
    else:
        stderr = _traced_in_process(argv, cwd)
    return sum(1 for line in stderr.splitlines() if line.startswith("progress-event "))


def _traced_in_process(argv: Sequence[str], cwd: str | os.PathLike[str] | None) -> str:
    """The command run by this process with COMPASS_PROGRESS_TRACE set: its stderr (its stdout dropped)."""
    import contextlib
    import io

    from bench.cli import main
    from bench.common import progress
    saved_events, saved_trace, here = progress._events, os.environ.get("COMPASS_PROGRESS_TRACE"), os.getcwd()
    progress._events = 0
    os.environ["COMPASS_PROGRESS_TRACE"] = "1"
    err = io.StringIO()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(list(argv))
        assert code == 0, (list(argv), code, err.getvalue()[-2000:])  # the whole run the kills are drawn from
    finally:
        os.chdir(here)
        progress._events = saved_events
        if saved_trace is None:
            os.environ.pop("COMPASS_PROGRESS_TRACE", None)
        else:
            os.environ["COMPASS_PROGRESS_TRACE"] = saved_trace
    return err.getvalue()


def run_killed(argv: Sequence[str], event: int, signal_name: str = "INT", forked: bool = False
               ) -> subprocess.CompletedProcess[str]:
    """The command, sent SIG<signal_name> (Ctrl-C by default) at its ``event``-th progress event."""
    return run_command(argv, {"COMPASS_KILL_AT_EVENT": str(event), "COMPASS_KILL_SIGNAL": signal_name},
                       forked=forked)
