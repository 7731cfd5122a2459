"""Each row of docs/bad-input.md, run: the message it names and the exit code it states."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from bench.cli import main
from tests import bad_input_cases

TABLE = Path(__file__).resolve().parents[3] / "docs" / "bad-input.md"


def _rows() -> dict[str, tuple[str, int]]:
    rows = {}
    for line in TABLE.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[3].isdigit():
            rows[cells[0]] = (cells[2].strip("`"), int(cells[3]))
    return rows


ROWS = _rows()


def _grbl_error_port(tmp_path):
    """A pty whose far end answers every line with error:20, as a confused controller would."""
    import threading
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def serve() -> None:
        buf = b""
        while not stop.is_set():
            try:
                import select
                ready, _, _ = select.select([master], [], [], 0.05)
                if not ready:
                    continue
                buf += os.read(master, 1024)
            except OSError:
                return
            while b"?" in buf or b"\n" in buf:
                if buf.startswith(b"?") or (b"?" in buf and buf.index(b"?") < buf.find(b"\n") % 10 ** 9):
                    i = buf.index(b"?")
                    buf = buf[:i] + buf[i + 1:]
                    os.write(master, b"<Idle|MPos:0.000,0.000,0.000,0.000|FS:0,0>\r\n")
                    continue
                line, _, buf = buf.partition(b"\n")
                if line.strip():
                    os.write(master, b"error:20\r\n")

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return os.ttyname(slave), (stop, thread, master, slave)


def _argv(name: str, tmp_path) -> list[str]:
    if name.startswith("port: nothing answers"):
        master, slave = os.openpty()
        _argv.keep = (master, slave)  # type: ignore[attr-defined]
        # short deadlines: the row is about what is said when nothing answers, not how long the defaults wait
        return ["info", "--port", os.ttyname(slave), "--timeout", "0.05", "--reset-wait", "0.3"]
    if name.startswith("profile: not TOML"):
        path = tmp_path / "bad.toml"
        path.write_text("noise_a_per_m = \n")
        return ["info", "--port", f"mock://?profile={path}"]
    if name.startswith("limits: low above high"):
        path = tmp_path / "limits.toml"
        path.write_text('version = "x"\n[limits.hard_iron_pct]\nlow = 2\nhigh = 1\n')
        return ["calibrate", "--port", "mock://", "--stage", "mock", "--limits", str(path), "--out", str(tmp_path)]
    if name.startswith("capture file"):
        path = tmp_path / "c.csv"
        content = {"capture file: empty": "", "capture file: not a number": "x,y\n1,abc\n",
                   "capture file: too little rotation": "x,y\n" + "\n".join(
                       f"{20 * __import__('math').cos(a / 57.3)},{20 * __import__('math').sin(a / 57.3)}"
                       for a in range(0, 60, 1)[:40]) + "\n"}[name]
        path.write_text(content)
        return ["fit", str(path)]
    if name.startswith("calibration file"):
        path = tmp_path / "cal.json"
        path.write_text({"calibration file: not JSON": "{not json",
                         "calibration file: a key missing": '{"model": "ELLIPSE"}'}[name])
        return ["heading", "--port", "mock://", "--cal", str(path), "--count", "1"]
    if name.startswith("stage reply: GRBL error"):
        port, _argv.grbl = _grbl_error_port(tmp_path)  # type: ignore[attr-defined]
        return ["calibrate", "--port", "mock://", "--stage", f"grbl:{port}", "--out", str(tmp_path), "--db",
                f"sqlite:///{tmp_path / 'r.sqlite'}"]
    fixed = {
        "port: no such device": ["info", "--port", "/dev/ttyNOPE-9"],
        "port: unknown scheme": ["info", "--port", "bogus://x"],
        "port: a mistyped scheme": ["info", "--port", "mokc://"],
        "port: none given": ["info"],
        "port: I2C bus missing": ["read", "--port", "i2c:17:0x2c"],
        "port: wrong I2C address": ["read", "--port", "mock-i2c://0x11"],
        "port: I2C over TCP, no port number": ["info", "--port", "i2c-tcp://127.0.0.1"],
        "port: I2C over TCP, nothing listening": ["info", "--port", "i2c-tcp://127.0.0.1:1"],
        "URL parameter: unknown key": ["info", "--port", "mock://?nois_a_per_m=1"],
        "URL parameter: malformed value": ["info", "--port", "mock://?noise_a_per_m=loud"],
        "URL parameter: out of range": ["info", "--port", "mock://?adc_bits=40"],
        "URL parameter: wrong link": ["info", "--port", "mock://?bit_flip_rate=0.1"],
        "profile: no such file": ["info", "--port", "mock://?profile=nowhere.toml"],
        "limits: no such file": ["calibrate", "--port", "mock://", "--stage", "mock", "--limits",
                                 str(tmp_path / "none.toml")],
        "database URL: unknown kind": ["results", "--db", "mysql://x/y"],
        "database URL: no server": ["results", "--db", "postgresql://nobody@127.0.0.1:1/x"],
        "stage reply: no such device": ["calibrate", "--port", "mock://", "--stage", "grbl:/dev/ttyNOPE-9", "--out",
                                        str(tmp_path), "--db", f"sqlite:///{tmp_path / 'r.sqlite'}"],
        "stage reply: no answer": ["calibrate", "--port", "mock://", "--stage", "grbl:loop://", "--out",
                                   str(tmp_path), "--db", f"sqlite:///{tmp_path / 'r.sqlite'}",
                                   "--stage-reply-timeout", "0.2"],  # the message, not the default's 2 s
    }
    return fixed[name]


def test_the_table_is_complete() -> None:
    assert len(ROWS) >= 50
    kinds = {name.split(":")[0] for name in ROWS}
    assert kinds == {"port", "URL parameter", "profile", "limits", "capture file", "calibration file",
                     "database URL", "stage reply", "number", "file", "output path", "simulator endpoint",
                     "interrupted", "invocation"}
    sections = re.findall(r"^## (.+)$", TABLE.read_text(), flags=re.M)
    assert sections[:3] == ["Ports", "Numbers", "Files"] and "Output paths" in sections


@pytest.fixture
def _processes():
    yield
    bad_input_cases.stop_processes()


@pytest.mark.parametrize("name", sorted(ROWS))
def test_row(name: str, tmp_path, capsys, monkeypatch, _processes) -> None:
    monkeypatch.delenv("COMPASS_PORT", raising=False)
    monkeypatch.chdir(tmp_path)  # nothing a row writes by default (a results database) lands in the tree
    fragment, code = ROWS[name]
    made = bad_input_cases.case(name, tmp_path, monkeypatch)
    argv, after = made if made is not None else (_argv(name, tmp_path), None)
    if callable(argv):
        got, out, err = argv()
    else:
        capsys.readouterr()  # what preparing the case printed is not the row's output
        got = main(argv)
        out, err = capsys.readouterr()
    assert got == code, (argv, err)
    assert "Traceback" not in err and "internal error" not in err, err
    said = [line for line in err.splitlines() if "error" in line or "notice" in line or "interrupted" in line]
    if made is not None:  # issue 18's rows: exactly one line, on stderr or (mock-control's answers) stdout
        said = said or [line for line in out.splitlines() if line.strip()]
        if code != 0:
            assert len(said) == 1, err
    assert said, err
    assert re.search(re.escape(fragment), said[0]), (fragment, err, out)
    if "secret" in " ".join(argv if isinstance(argv, list) else []):
        assert "secret" not in out + err
    if after is not None:
        after()
