"""The bad-input rows of issue 18 (numbers, files, calibrations, databases, output paths, simulator
endpoints, interrupted work): how each is produced, and what must be left untouched after it.

Each case takes pytest's tmp_path and returns (argv, after): argv for bench.cli.main (or a callable
returning (code, out, err) for a case that must run in another process), after() checks the files.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import stat
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

Case = tuple[Any, Callable[[], None] | None]


def capture_file(directory: Path, name: str = "capture.csv", scale: float = 1.0) -> Path:
    """A 72-point capture of a slightly elliptic, offset circle with its known headings."""
    lines = ["x,y,heading_deg"]
    for i in range(72):
        heading = i * 5.0
        a = math.radians(heading)
        lines.append(f"{scale * (3.0 + 20.0 * math.cos(a))!r},{scale * (-1.0 - 19.0 * math.sin(a))!r},{heading!r}")
    path = directory / name
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def cal_file(directory: Path, matrix: list[list[float]] | None = None) -> Path:
    from bench.cli import main
    cal = directory / "cal.json"
    assert main(["fit", str(capture_file(directory)), "--out", str(cal), "--json"]) == 0
    if matrix is not None:
        data = json.loads(cal.read_text())
        data["matrix"] = matrix
        cal.write_text(json.dumps(data))
    return cal


def _unchanged(path: Path) -> Callable[[], None]:
    before = path.read_bytes()
    mode = os.stat(path).st_mode

    def check() -> None:
        assert path.read_bytes() == before and os.stat(path).st_mode == mode, f"{path} was changed"
    return check


def _absent(*paths: Path) -> Callable[[], None]:
    def check() -> None:
        for path in paths:
            assert not os.path.lexists(path), f"{path} was created"
    return check


def _kind_kept(path: Path, test: Callable[[int], bool]) -> Callable[[], None]:
    def check() -> None:
        assert test(os.lstat(path).st_mode), f"{path} is no longer what it was"
    return check


def _mock_tcp() -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "bench", "mock", "--tcp", "127.0.0.1:0"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    proc.stdout.readline()
    control = proc.stdout.readline().strip().split(" ", 1)[1]
    _LIVE.append(proc)
    return proc, control


_LIVE: list[subprocess.Popen] = []


def stop_processes() -> None:
    while _LIVE:
        proc = _LIVE.pop()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


# --- numbers -------------------------------------------------------------------------------------

def _numbers(name: str, tmp: Path) -> Case:
    db = f"sqlite:///{tmp / 'r.sqlite'}"
    argv = {
        "number: too few calibrate steps": ["calibrate", "--port", "mock://", "--stage", "mock", "--steps", "0",
                                            "--out", str(tmp / "rep"), "--db", db],
        "number: negative capture interval": ["capture", "--port", "mock://", "--free", "--interval", "-1",
                                              "--csv", str(tmp / "c.csv")],
        "number: negative stage settling": ["calibrate", "--port", "mock://", "--stage", "mock", "--stage-settle",
                                            "-1", "--out", str(tmp / "rep"), "--db", db],
        "number: zero stage reply timeout": ["calibrate", "--port", "mock://", "--stage", "mock",
                                             "--stage-reply-timeout", "0", "--out", str(tmp / "rep"), "--db", db],
        "number: infinite timeout": ["info", "--port", "mock://", "--timeout", "inf"],
        "number: unknown field unit": ["fit", str(capture_file(tmp)), "--unit", "furlongs"],
        "number: tumble without --free": ["capture", "--port", "mock://", "--stage", "mock", "--tumble-deg", "30",
                                          "--csv", str(tmp / "c.csv")],
        "number: negative results limit": ["results", "--db", db, "--limit", "-1"],
        "number: a results limit beyond what the database holds": ["results", "--db", db, "--limit",
                                                                   "99999999999999999999999"],
        "number: a coil tempco ten times the note's": ["cal", "coil-tempco", "--port", "mock://", "--coil-tempco",
                                                      "0.01,0.5"],
        "number: an unknown chamber": ["chamber", "--port", "mock://", "--chamber", "oven"],
        "number: a chamber run with --open-loop": ["calibrate", "--port", "mock://", "--stage", "mock", "--chamber",
                                                   "mock", "--open-loop", "--out", str(tmp / "rep"), "--db", db],
        "number: zero station deadline": ["calibrate", "--port", "mock://", "--stage", "mock", "--deadline", "0",
                                          "--out", str(tmp / "rep"), "--db", db],
        "number: negative power-off time": ["calibrate", "--port", "mock://", "--stage", "mock", "--power-off", "-1",
                                            "--out", str(tmp / "rep"), "--db", db],
        "number: period below the board's minimum (legal, with a notice)": [
            "stream", "--port", "mock://", "--seconds", "0.2", "--period-us", "1"],
    }.get(name)
    if argv is not None:
        return argv, _absent(tmp / "c.csv", tmp / "rep", tmp / "r.sqlite")
    assert name == "number: declination and place together", name
    return ["apply", str(capture_file(tmp)), "--cal", str(cal_file(tmp)), "--lat", "50", "--lon", "10",
            "--declination", "3"], None


# --- files and calibrations ------------------------------------------------------------------------

def _files(name: str, tmp: Path) -> Case:
    if name == "file: a non-ASCII name (legal)":
        return ["fit", str(capture_file(tmp, "cäpture Ω.csv"))], None
    if name == "file: values of 1e200":
        return ["fit", str(capture_file(tmp, scale=1e199))], None
    if name == "file: nvm_file is not an NVM image":
        notes = tmp / "notes.txt"
        notes.write_text("my notes, not an NVM image\n")
        return ["info", "--port", f"mock://?nvm_file={notes}"], _unchanged(notes)
    if name == "calibration file: a singular matrix":
        cal = cal_file(tmp, [[1, 1, 0], [1, 1, 0], [0, 0, 1]])
        return ["heading", "--port", "mock://", "--cal", str(cal), "--count", "1"], _unchanged(cal)
    assert name == "calibration file: a 1e308 matrix", name
    cal = cal_file(tmp, [[1e308, 0, 0], [0, 1e308, 0], [0, 0, 1]])
    return ["apply", str(capture_file(tmp)), "--cal", str(cal)], _unchanged(cal)


# --- databases -------------------------------------------------------------------------------------

def _foreign_sqlite(path: Path) -> Path:
    """Another program's SQLite file: a table of its own."""
    import sqlite3
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE notes (line TEXT)")
    conn.execute("INSERT INTO notes VALUES ('not compass-bench data')")
    conn.commit()
    conn.close()
    return path


def _databases(name: str, tmp: Path) -> Case:
    if name == "database URL: SQLite file missing":
        return ["results", "--db", f"sqlite:///{tmp / 'typo.sqlite'}"], _absent(tmp / "typo.sqlite")
    if name in ("database URL: another program's SQLite file", "database URL: another program's SQLite file "
                                                                 "(calibrate)"):
        other = _foreign_sqlite(tmp / "other.sqlite")
        unchanged, no_wal = _unchanged(other), _absent(tmp / "other.sqlite-wal", tmp / "rep")

        def both() -> None:
            unchanged()
            no_wal()
        if name.endswith("(calibrate)"):
            return (["calibrate", "--port", "mock://", "--stage", "mock", "--db", f"sqlite:///{other}", "--out",
                     str(tmp / "rep")], both)
        return ["results", "--db", f"sqlite:///{other}"], both
    if name == "database URL: a 0-byte file":
        empty = tmp / "empty.sqlite"
        empty.write_bytes(b"")
        return ["results", "--db", f"sqlite:///{empty}"], _unchanged(empty)
    if name == "database URL: a folder":
        return ["results", "--db", f"sqlite:///{tmp}"], _kind_kept(tmp, stat.S_ISDIR)
    if name == "database URL: random bytes":
        junk = tmp / "junk.sqlite"
        junk.write_bytes(bytes(range(256)) * 16)
        return ["calibrate", "--port", "mock://", "--stage", "mock", "--db", f"sqlite:///{junk}", "--out",
                str(tmp / "rep")], _unchanged(junk)
    url = {"database URL: password in the query": "postgresql://u@127.0.0.1:1/db?password=secret",
           "database URL: a password with a bad percent escape": "postgresql://u:secret%zz@127.0.0.1:1/x",
           "database URL: a password in options": "postgresql://u@127.0.0.1:1/x?options=-c%20password%3Dsecret5",
           "database URL: malformed, with a password": "postgresql://u:secret@[127.0.0.1/db"}[name]
    return ["results", "--db", url], None


# --- output paths ----------------------------------------------------------------------------------

def _read_only_run(tmp: Path) -> Any:
    """fit --out into a folder the user cannot write: as this user, or as 'nobody' when we are root."""
    if os.geteuid() != 0:
        ro = tmp / "ro"
        ro.mkdir()
        os.chmod(ro, 0o555)
        return ["fit", str(capture_file(tmp)), "--out", str(ro / "cal.json")], _absent(ro / "cal.json")
    if shutil.which("setpriv") is None:
        import pytest
        pytest.skip("running as root without setpriv: no unprivileged user to try a read-only folder with")
    import tempfile
    base = Path(tempfile.mkdtemp(prefix="compass-ro-"))
    os.chmod(base, 0o755)
    ro = base / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    os.chmod(capture_file(base), 0o644)

    def run() -> tuple[int, str, str]:
        proc = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable, "-m",
                               "bench", "fit", str(base / "capture.csv"), "--out", str(ro / "cal.json")],
                              capture_output=True, text=True, timeout=120, cwd=base)
        return proc.returncode, proc.stdout, proc.stderr

    def after() -> None:
        assert not (ro / "cal.json").exists()
        shutil.rmtree(base)
    return run, after


def _output_paths(name: str, tmp: Path) -> Case:
    if name == "output path: a device":
        return ["fit", str(capture_file(tmp)), "--out", "/dev/full"], _kind_kept(Path("/dev/full"), stat.S_ISCHR)
    if name == "output path: a FIFO":
        fifo = tmp / "fifo.csv"
        os.mkfifo(fifo)
        return (["capture", "--port", "mock://", "--stage", "mock", "--csv", str(fifo)],
                _kind_kept(fifo, stat.S_ISFIFO))
    if name == "output path: a folder":
        return ["fit", str(capture_file(tmp)), "--out", str(tmp)], _kind_kept(tmp, stat.S_ISDIR)
    if name == "output path: a missing folder":
        return ["stream", "--port", "mock://", "--seconds", "0.2", "--csv", str(tmp / "nope" / "k.csv")], \
            _absent(tmp / "nope")
    if name == "output path: a symlink to a device":
        from bench.station.results import ResultsStore
        ResultsStore(f"sqlite:///{tmp / 'r.sqlite'}").close()
        link = tmp / "runs.csv"
        link.symlink_to("/dev/null")
        return (["results", "--db", f"sqlite:///{tmp / 'r.sqlite'}", "--csv", str(link)],
                _kind_kept(link, stat.S_ISLNK))
    if name == "output path: characterise into a file":
        target = tmp / "report"
        target.write_text("a file\n")
        return ["characterise", "--port", "mock://", "--out", str(target)], _unchanged(target)
    if name == "output path: calibrate into a missing folder":
        return (["calibrate", "--port", "mock://", "--stage", "mock", "--out", str(tmp / "nope" / "reports"),
                 "--db", f"sqlite:///{tmp / 'r.sqlite'}"], _absent(tmp / "nope", tmp / "r.sqlite"))
    if name == "output path: a read-only folder":
        return _read_only_run(tmp)
    if name.startswith("output path: the same file"):
        return _same_file(name, tmp)
    if name == "output path: --board-reports is a file":
        from bench.station.results import ResultsStore
        ResultsStore(f"sqlite:///{tmp / 'r.sqlite'}").close()
        target = tmp / "reports.txt"
        target.write_text("a file\n")
        return (["results", "--db", f"sqlite:///{tmp / 'r.sqlite'}", "--board-reports", str(target)],
                _unchanged(target))
    assert name == "output path: the port fails first", name
    csv = tmp / "k.csv"
    csv.write_text("the user's earlier stream\n")
    return ["stream", "--port", "/dev/ttyNOPE", "--csv", str(csv)], _unchanged(csv)


def _same_file(name: str, tmp: Path) -> Case:
    """An output that is one of the command's inputs, or another of its outputs (issue 29's seven ways)."""
    capture = capture_file(tmp, "in.csv")
    db = tmp / "db.sqlite"
    if "--db" in name:
        from bench.station.results import ResultsStore
        ResultsStore(f"sqlite:///{db}").close()
    nvm = tmp / "b.nvm"
    if "NVM" in name:
        from bench.cli import main
        assert main(["info", "--port", f"mock://?nvm_file={nvm}"]) == 0  # the board's memory, kept in a file
    link = tmp / "link.csv"
    link.symlink_to(capture.name)
    capture, db, nvm, link = (Path(p.name) for p in (capture, db, nvm, link))  # the test runs in tmp: names as typed
    runs = {
        "output path: the same file as the capture (fit --out)": (["fit", str(capture), "--out", str(capture)],
                                                                  capture),
        "output path: the same file as the capture (fit --png)": (["fit", str(capture), "--png", str(capture)],
                                                                  capture),
        "output path: the same file as the capture, through a link": (["fit", str(capture), "--out", str(link)],
                                                                       capture),
        "output path: the same file as --out (fit --png)": (["fit", str(capture), "--out", "x.json",
                                                             "--png", "x.json"], None),
        "output path: the same file as --db (results --csv)": (["results", "--db", f"sqlite:///{db}", "--csv",
                                                                str(db)], db),
        "output path: the same file as --db (results --report)": (["results", "--db", f"sqlite:///{db}", "--report",
                                                                   str(db)], db),
        "output path: the same file as the board's NVM (capture --csv)": (
            ["capture", "--port", f"mock://?nvm_file={nvm}", "--stage", "mock", "--csv", str(nvm)], nvm),
        "output path: the same file as --csv (capture --png)": (
            ["capture", "--port", "mock://", "--stage", "mock", "--csv", "same.out", "--png",
             "same.out"], None),
    }
    argv, kept = runs[name]
    return argv, _unchanged(tmp / kept) if kept is not None else _absent(tmp / "x.json", tmp / "same.out")


# --- simulator endpoints ---------------------------------------------------------------------------

def _endpoints(name: str, tmp: Path) -> Case:
    if name == "simulator endpoint: a name that is not loopback":
        return ["mock", "--tcp", "127.example.invalid:0"], None
    if name == "simulator endpoint: nothing listening":
        import socket
        probe = socket.socket()
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
        return ["mock-control", f"127.0.0.1:{port}", "ping"], None
    proc, control = _mock_tcp()
    if name == "simulator endpoint: a 17th control client":
        import socket
        host, _, port = control.rpartition(":")
        held = [socket.create_connection((host, int(port)), timeout=10) for _ in range(16)]
        for sock in held:  # each is served (the endpoint has seen all 16) before the 17th comes
            sock.sendall(b"ping\n")
            assert sock.recv(64) == b"ok pong\n"

        def freed() -> None:
            from bench.cli import main
            for sock in held:
                sock.close()
            assert proc.poll() is None and main(["mock-control", control, "ping"]) == 0
        return ["mock-control", control, "ping"], freed
    words = {"simulator endpoint: a NaN field": ["field", "nan", "0", "0"],
             "simulator endpoint: a huge sensitivity": ["set", "sensitivity_scale", "1e308"]}[name]

    def still_serving() -> None:
        from bench.cli import main
        assert proc.poll() is None, "the simulator died"
        assert main(["mock-control", control, "ping"]) == 0
    return ["mock-control", control, *words], still_serving


# --- interrupted work -----------------------------------------------------------------------------

def _interrupted(name: str, tmp: Path, monkeypatch: Any) -> Case:
    if name == "interrupted: a power cut planned past the write (legal)":
        return ["cal", "write", str(cal_file(tmp)), "--port", "mock://?power_cut_at_byte=100000"], None
    assert name == "interrupted: Ctrl-C during stream --csv", name
    from bench.common import progress
    monkeypatch.setattr(progress, "_events", 0)
    monkeypatch.setenv("COMPASS_KILL_AT_EVENT", "3")  # SIGINT to ourselves at the 3rd progress event: Ctrl-C
    csv = tmp / "k.csv"
    csv.write_text("old\n")

    def whole() -> None:
        lines = [line for line in csv.read_text().splitlines() if not line.startswith("#")]  # after the metadata
        assert lines[0].startswith("counter,") and len(lines) > 10
        assert len({line.count(",") for line in lines}) == 1, "a torn line"
        assert not (tmp / "k.csv.partial").exists()
    return ["stream", "--port", "mock://", "--seconds", "30", "--csv", str(csv)], whole


def _as_module(module: str, argv: list[str], cwd: Path) -> Any:
    def run() -> tuple[int, str, str]:
        env = {k: v for k, v in os.environ.items() if k != "COMPASS_PORT"}
        proc = subprocess.run([sys.executable, "-m", module, *argv], capture_output=True, text=True, timeout=120,
                              cwd=cwd, env=env)
        return proc.returncode, proc.stdout, proc.stderr
    return run


def _held_pty() -> str:
    """A simulator's pty held by a compass-bench process (a live heading, its first reading printed)."""
    sim = subprocess.Popen([sys.executable, "-m", "bench", "mock", "--pty", "mock://?profile=ideal"],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    _LIVE.append(sim)
    assert sim.stdout is not None
    pty = sim.stdout.readline().strip()
    holder = subprocess.Popen([sys.executable, "-m", "bench", "--port", pty, "heading", "--raw"],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    _LIVE.append(holder)
    assert holder.stdout is not None and holder.stdout.readline()
    return pty


def _ports(name: str, tmp: Path) -> Case:
    if name == "port: in use by another compass-bench process":
        return ["info", "--port", _held_pty()], None
    if name == "port: hwgrep finds no port":
        return ["info", "--port", "hwgrep://SER=NOPE"], None
    if name == "port: unknown power switch":
        return (["calibrate", "--port", "mock://", "--stage", "mock", "--power", "plug:1", "--db",
                 f"sqlite:///{tmp / 'r.sqlite'}", "--out", str(tmp / "rep")], _absent(tmp / "rep", tmp / "r.sqlite"))
    if name == "port: a GRBL stage that does not exist":
        return (["calibrate", "--port", "mock://", "--stage", "grbl:/dev/nope", "--db", f"sqlite:///{tmp / 'r.sqlite'}",
                 "--out", str(tmp / "rep")], _absent(tmp / "rep"))
    if name == "port: a characterisation over I2C (legal: it ends)":
        # on simulated time (host and board share one clock in process): that it ends is the row's point, and the
        # sweeps, streams and settling it waits through cost no real time
        return ["characterise", "--port", "mock-i2c://?simulated_time=true", "--out", str(tmp / "ch")], None
    assert name == "port: a stream over I2C (legal: it ends)", name
    return ["stream", "--port", "mock-i2c://", "--seconds", "0.5"], None


# --- the input rule and the calibration field ranges (issue 29) ------------------------------------

def _edited_cal(tmp: Path, **fields: Any) -> Path:
    cal = cal_file(tmp)
    data = json.loads(cal.read_text())
    data.update(fields)
    cal.write_text(json.dumps(data))
    return cal


def _board_nvm(tmp: Path) -> Path:
    """A simulated board whose memory is a file: a refused write leaves it as it was."""
    from bench.cli import main
    nvm = tmp / "board.nvm"
    assert main(["info", "--port", f"mock://?nvm_file={nvm}"]) == 0
    return nvm


def _cal_range(name: str, tmp: Path) -> Case:
    fields = {"heading offset of 1e308": {"heading_offset_deg": 1e308}, "field strength 0": {"field_strength": 0},
              "an unknown unit": {"unit": "furlongs"}}
    what = next(k for k in fields if k in name)
    cal = _edited_cal(tmp, **fields[what])
    if name.endswith("(cal write)"):
        nvm = _board_nvm(tmp)
        return ["cal", "write", str(cal), "--port", f"mock://?nvm_file={nvm}"], _unchanged(nvm)
    if name.endswith("(heading)"):
        return ["heading", "--port", "mock://", "--cal", str(cal), "--count", "1"], _unchanged(cal)
    return ["apply", str(capture_file(tmp)), "--cal", str(cal)], _unchanged(cal)


def _special_file(tmp: Path, what: str) -> Path:
    if what == "fifo":
        path = tmp / "fifo"
        os.mkfifo(path)
        return path
    if what == "loop":
        (tmp / "loop-a").symlink_to("loop-b")
        (tmp / "loop-b").symlink_to("loop-a")
        return tmp / "loop-a"
    if what == "huge":
        path = tmp / "huge.csv"
        with open(path, "wb") as handle:  # sparse: 300 MiB that take no disk
            handle.truncate(300 * 1024 * 1024)
        return path
    if what == "deep":
        path = tmp / "deep.json"
        path.write_text("[" * 100_000)
        return path
    if what == "bigint":
        path = tmp / "bigint.json"
        path.write_text('{"model": "ELLIPSE", "dims": ' + "9" * 5000 + "}")
        return path
    assert what == "random", what
    path = tmp / "random.toml"
    path.write_bytes(bytes((i * 167 + 13) % 256 for i in range(4096)))
    return path


def _input_rule(name: str, tmp: Path) -> Case:
    rows: dict[str, tuple[str, Callable[[Path], list[str]]]] = {
        "capture file: /dev/zero": ("", lambda p: ["fit", "/dev/zero"]),
        "capture file: a FIFO with no writer": ("fifo", lambda p: ["fit", str(p)]),
        "capture file: a symbolic link loop": ("loop", lambda p: ["fit", str(p)]),
        "capture file: beyond 256 MiB": ("huge", lambda p: ["fit", str(p)]),
        "calibration file: /dev/zero (cal write)": ("", lambda p: ["cal", "write", "/dev/zero", "--port", "mock://"]),
        "calibration file: a FIFO with no writer": ("fifo", lambda p: ["apply", str(capture_file(tmp)), "--cal",
                                                                       str(p)]),
        "calibration file: 100,000 nested brackets": ("deep", lambda p: ["heading", "--port", "mock://", "--cal",
                                                                          str(p), "--count", "1"]),
        "calibration file: an integer of 5,000 digits": ("bigint", lambda p: ["apply", str(capture_file(tmp)),
                                                                               "--cal", str(p)]),
        "limits: a FIFO with no writer": ("fifo", lambda p: ["calibrate", "--port", "mock://", "--stage", "mock",
                                                             "--limits", str(p), "--out", str(tmp / "rep")]),
        "file: a station file that is a FIFO": ("fifo", lambda p: ["calibrate", "--station", str(p), "--out",
                                                                   str(tmp / "rep")]),
        "file: a station file of random bytes": ("random", lambda p: ["calibrate", "--station", str(p), "--out",
                                                                      str(tmp / "rep")]),
    }
    what, argv = rows[name]
    path = _special_file(tmp, what) if what else Path("/dev/zero")
    if what in ("fifo", "loop"):
        return argv(path), _kind_kept(path, stat.S_ISFIFO if what == "fifo" else stat.S_ISLNK)
    if what == "":
        return argv(path), _kind_kept(path, stat.S_ISCHR)
    return argv(path), _unchanged(path) if what != "huge" else None


ISSUE_29_INPUT_ROWS = ("capture file: /dev/zero", "capture file: a FIFO with no writer",
                       "capture file: a symbolic link loop", "capture file: beyond 256 MiB",
                       "calibration file: /dev/zero (cal write)", "calibration file: a FIFO with no writer",
                       "calibration file: 100,000 nested brackets", "calibration file: an integer of 5,000 digits",
                       "limits: a FIFO with no writer", "file: a station file that is a FIFO",
                       "file: a station file of random bytes")


def case(name: str, tmp: Path, monkeypatch: Any) -> Case | None:
    group = name.split(":")[0]
    if name in ISSUE_29_INPUT_ROWS:
        return _input_rule(name, tmp)
    if name.startswith("calibration file: out of range, "):
        return _cal_range(name, tmp)
    if name in ("port: a GRBL stage that does not exist", "port: a stream over I2C (legal: it ends)",
                "port: a characterisation over I2C (legal: it ends)", "port: in use by another compass-bench process",
                "port: hwgrep finds no port", "port: unknown power switch"):
        return _ports(name, tmp)
    if name == "invocation: python -m bench.cli, a usage error":
        return _as_module("bench.cli", ["capture", "--port", "mock://", "--csv", "x.csv"], tmp), _absent(tmp / "x.csv")
    if name == "invocation: python -m bench, a usage error":
        return _as_module("bench", ["calibrate", "--port", "mock://"], tmp), None
    if group == "number":
        return _numbers(name, tmp)
    if group == "file" or name.startswith("calibration file: a singular") or name.startswith(
            "calibration file: a 1e308"):
        return _files(name, tmp)
    if name.startswith("database URL: ") and name in ("database URL: SQLite file missing",
                                                      "database URL: password in the query",
                                                      "database URL: malformed, with a password",
                                                      "database URL: another program's SQLite file",
                                                      "database URL: another program's SQLite file (calibrate)",
                                                      "database URL: a 0-byte file", "database URL: a folder",
                                                      "database URL: a password with a bad percent escape",
                                                      "database URL: a password in options",
                                                      "database URL: random bytes"):
        return _databases(name, tmp)
    if group == "output path":
        return _output_paths(name, tmp)
    if group == "simulator endpoint":
        return _endpoints(name, tmp)
    if group == "interrupted":
        return _interrupted(name, tmp, monkeypatch)
    return None
