"""compass-bench station serve: the production line's page in the browser (bench/web)."""

from __future__ import annotations

import argparse
import functools
import gc
import sys
import time
from pathlib import Path
from typing import Any

from bench.cli.context import EXIT_OK, UsageError, add_open_loop_flag, open_port, open_stage
from bench.station import DEFAULT_DB_URL
from bench.station.outcome import EXIT_ABORTED


def web_bind(args: argparse.Namespace) -> tuple[Any, str | None, bool]:
    """--bind and --token checked: (bind, token or None, generated?); the web extra checked too."""
    from bench.web.server import parse_bind, require_web, token_for
    require_web()
    try:
        bind = parse_bind(args.bind)
        token, generated = token_for(bind, args.token)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return bind, token, generated


def web_listen(bind: Any) -> Any:
    from bench.web.server import listen
    try:
        return listen(bind)
    except OSError as exc:
        raise UsageError(str(exc)) from None


def announce(what: str, bind: Any, sock: Any, token: str | None, generated: bool) -> None:
    """Where the page is, with its token; on stderr, so --json output stays clean."""
    url = bind.url(int(sock.getsockname()[1]))
    if token is not None:
        url += f"?token={token}"
    print(f"{what}: {url}", file=sys.stderr, flush=True)
    if generated:
        print("  (a token was generated because the page is reachable from other machines: give the whole address "
              "to the operators, or choose one with --token)", file=sys.stderr, flush=True)


def cmd_station_serve(args: argparse.Namespace) -> int:
    from bench.cli.context import check_stage, stage_options
    from bench.cli.station_cmds import station_setup
    from bench.web.app import station_asgi
    from bench.web.server import ServerThread
    from bench.web.station import StationApp

    bind, token, generated = web_bind(args)
    if args.steps < 12 or args.steps > 3600:
        raise UsageError(f"--steps {args.steps}: 12..3600 turntable steps (default 36)")
    stage_kw = stage_options(args)
    fixtures, limits, store, settings = station_setup(args)
    for fixture in fixtures:  # a stage no fixture could ever open is refused now, not on a card later
        check_stage(fixture.stage, f"fixture {fixture.name}: ")
    out_dir = Path(args.out)

    def stage_for(spec: str, board: Any) -> Any:
        try:
            return open_stage(spec, board, connect=False, **stage_kw)
        except UsageError as exc:  # a fixture's stage misspelt: that fixture's card says so, the others run
            raise ValueError(str(exc)) from None

    app_state = StationApp(fixtures, limits, store, out_dir, settings, open_port, stage_for, timeout_s=args.timeout,
                           announce=functools.partial(print, file=sys.stderr, flush=True))
    sock = web_listen(bind)
    announce(f"station page ({len(fixtures)} fixture{'s' if len(fixtures) != 1 else ''})", bind, sock, token,
             generated)
    server = ServerThread(station_asgi(app_state, token, out_dir), sock, graceful_s=1).start()
    try:
        try:
            while server.thread.is_alive():  # polled: a Ctrl-C inside Thread.join can mark a live thread stopped
                time.sleep(0.2)
        except KeyboardInterrupt:
            stop_station(app_state)
            return EXIT_ABORTED
        return EXIT_OK
    finally:
        app_state.shutdown()  # nothing left to do after stop_station; the runs stopped if the server died
        server.stop()
        store.close()
        # everything is recorded and closed: the interpreter's last garbage collection over this heap (numpy,
        # matplotlib, the simulator) took 1-2 s of a stopping station on a loaded machine; frozen, the heap
        # is left to the operating system
        gc.freeze()


def stop_station(station: Any) -> None:
    """Ctrl-C on station serve: no new boards; running boards stop at their next step (a second Ctrl-C: at
    once) and are recorded, each verdict pushed to every open page as it is recorded; then the pages are told
    the station stopped and their streams end."""
    running = station.begin_stop()
    say = functools.partial(print, file=sys.stderr, flush=True)
    if running:
        say(f"\ncompass-bench: stopping the station: no new boards; fixture{'s' if len(running) > 1 else ''} "
            f"{', '.join(running)} stop{'s' if len(running) == 1 else ''} at the next step and "
            f"{'are' if len(running) > 1 else 'is'} recorded (Ctrl-C again to stop at once)")
    try:
        while not station.wait_runs(0.2):
            pass
    except KeyboardInterrupt:
        say("compass-bench: stopping at once: each run is interrupted and recorded")
        station.stop_now()
        while not station.wait_runs(0.2):
            pass
    station.finish_stop()
    say("compass-bench: station stopped")


def web_flags(p: argparse.ArgumentParser, default_bind: str = "127.0.0.1:8080") -> None:
    p.add_argument("--bind", default=default_bind, metavar="HOST:PORT",
                   help=f"where the page listens (default {default_bind}: this machine only; any other address "
                        f"needs a token)")
    p.add_argument("--token", metavar="T", help="the token every request must carry (default: none on loopback, "
                                               "else generated and printed)")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    from bench.cli.context import stage_flags
    p = sub.add_parser("station", parents=[common], help="the production line's page in the browser")
    verbs = p.add_subparsers(dest="station_command", metavar="ACTION", required=True)
    s = verbs.add_parser("serve", parents=[common], help="serve the station page: every fixture live, verdicts, "
                                                         "history and SPC")
    s.add_argument("--station", metavar="FILE", help="station TOML: fixtures, limits, database (as calibrate)")
    s.add_argument("--fixture", action="append", metavar="PORT=STAGE",
                   help="a fixture; repeat for several ({n}: the board's number at it, {serial}: the scanned serial)")
    s.add_argument("--stage", help="the stage of --port: mock, manual (the page asks the operator) or grbl:PORT")
    stage_flags(s)
    s.add_argument("--limits", metavar="FILE", help="limits TOML (default: the shipped default limits)")
    s.add_argument("--db", metavar="URL", help=f"results database (default {DEFAULT_DB_URL})")
    s.add_argument("--station-id", help="recorded with each result; the history shown is this station's")
    s.add_argument("--operator", help="recorded with each result when the page names no operator")
    s.add_argument("--steps", type=int, default=36, help="turntable steps of the capture (default 36)")
    s.add_argument("--out", default="compass-reports", help="folder for the reports (default compass-reports)")
    web_flags(s)
    add_open_loop_flag(s)
    s.set_defaults(func=cmd_station_serve)


class LiveSession:
    """capture --live: the page in a thread of this process while the capture runs in the main one."""

    def __init__(self, live: Any, server: Any) -> None:
        self.live, self.server = live, server
        self.capture = live.capture

    def progress_hook(self, bar: Any) -> Any:
        def hook(done: int, total: int, note: str = "") -> None:
            bar(done, total, note)
            self.live.progress(done, total, note)
        return hook

    def run(self, capture_fn: Any) -> Any:
        from bench.web.live_capture import LiveStop
        try:
            return capture_fn()
        except LiveStop as stop:
            print(f"capture: stopped: {stop}", file=sys.stderr, flush=True)
            return self.capture

    def done(self, data: dict[str, Any], writer: Any = None, board_serial: str = "") -> None:
        """The capture's files are written: the page shows the end; it stays up until Ctrl-C. With every gate
        passed and a ``writer``, the page offers to write the calibration into the board, with a code shown
        here that the page must give."""
        self.live.finish({"csv": data.get("csv", ""), "png": data.get("png", "")})
        if writer is not None and self.live.result.get("passed"):
            code = self.live.offer_write(board_serial, writer)
            print(f"capture: every gate passed: 'Write to board' on the page writes this calibration into board "
                  f"{board_serial}, with the code {code}", file=sys.stderr, flush=True)
        print("capture: done; the live page stays up until Ctrl-C", file=sys.stderr, flush=True)
        try:
            while self.server.thread.is_alive():
                self.server.thread.join(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            self.server.stop()


def start_live_capture(args: argparse.Namespace, title: str, fit: Any, stop_when_passed: bool) -> LiveSession:
    """Serve the live page, print where, and wait for a browser to open it before the capture starts."""
    from bench.web.app import capture_asgi
    from bench.web.live_capture import LiveCapture
    from bench.web.server import ServerThread

    bind, token, generated = web_bind(args)
    sock = web_listen(bind)
    live = LiveCapture(title, fit, stop_when_passed=stop_when_passed)
    server = ServerThread(capture_asgi(live, token), sock).start()
    announce("live capture page", bind, sock, token, generated)
    print("capture: waiting for the page to be opened (Ctrl-C gives up)", file=sys.stderr, flush=True)
    try:
        live.wait_for_viewer()
    except KeyboardInterrupt:
        server.stop()
        raise
    return LiveSession(live, server)
