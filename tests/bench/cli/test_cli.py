"""compass-bench from the outside: JSON output, the pty and TCP simulators, and one-line errors."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from bench.cli import EXIT_DEVICE, EXIT_LINK, EXIT_PROTOCOL, EXIT_TIMEOUT, EXIT_USAGE, main
from firmware_protocol import messages as m
from firmware_protocol.framing import Frame, FrameDecoder
from tests import oracle


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_info_json_has_the_contract_keys(capsys) -> None:
    code, out, err = run(capsys, "--port", "mock://", "info", "--json")
    assert code == 0, err
    info = json.loads(out)
    assert {"protocol_version", "firmware_version", "serial_number", "axes"} <= info.keys()
    assert info["protocol_version"] in (1, 2) and info["axes"] == "xy"


def test_port_after_the_command_and_from_the_environment(capsys, monkeypatch) -> None:
    code, out, _ = run(capsys, "info", "--port", "mock://?serial_number=BENCH-7", "--json")
    assert code == 0 and json.loads(out)["serial_number"] == "BENCH-7"
    monkeypatch.setenv("COMPASS_PORT", "mock://?serial_number=ENV-1")
    code, out, _ = run(capsys, "info", "--json")
    assert code == 0 and json.loads(out)["serial_number"] == "ENV-1"


def test_read_json_flip_cancels_the_offset(capsys) -> None:
    url = "mock://?profile=typical&seed=9&noise_a_per_m=0"
    from mocks import simulation_for_url
    sim = simulation_for_url(url)
    true, sensed = oracle.true_board(sim), oracle.field_along_sensors(sim)
    code, out, err = run(capsys, "info", "--port", url, "--json")
    assert code == 0, err
    nominal = oracle.Board.nominal(json.loads(out))  # Table 1's 16 (mV/V)/(kA/m) and the board's IDENTIFY
    code, out, err = run(capsys, "read", "--port", url, "--json", "--open-loop")
    assert code == 0, err
    data = json.loads(out)
    assert data["mode"] == "open_loop"
    for i, name in enumerate(("x", "y")):
        axis = data["axes"][name]
        assert axis["offset_mv_per_v"] == pytest.approx(oracle.host_offset_mv_per_v(true, nominal, i), abs=2e-4)
        assert axis["field_a_per_m"] == pytest.approx(oracle.host_field_a_per_m(true, nominal, i, sensed[i]),
                                                      abs=0.02)
    # the default, through the feedback loop (eq. 9): the field itself, whatever the bridge's sensitivity
    # and gain; the coil current is minus the field over the coil's 22 A/m per mA
    code, out, err = run(capsys, "read", "--port", url, "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["mode"] == "feedback"
    for i, name in enumerate(("x", "y")):
        axis = data["axes"][name]
        assert axis["field_a_per_m"] == pytest.approx(sensed[i], abs=0.01)
        assert axis["current_ma"] == pytest.approx(-sensed[i] / 22.0, abs=0.001)
        assert axis["offset_mv_per_v"] == pytest.approx(oracle.host_offset_mv_per_v(true, nominal, i), abs=2e-4)
    code, out, err = run(capsys, "read", "--port", url, "--json", "--no-flip")
    assert code == 0, err
    raw = json.loads(out)
    assert raw["flip"] is False and "level_mv_per_v" in raw["axes"]["x"]


def _spawn_mock(*args: str, count: int = 2) -> tuple[subprocess.Popen, list[str]]:
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "mock", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    lines = [proc.stdout.readline().strip() for _ in range(count)]
    if not lines[0]:
        proc.kill()
        raise AssertionError(f"mock did not start: {proc.stderr.read() if proc.stderr else ''}")
    return proc, lines


@contextmanager
def mock_process(*args: str, count: int = 2) -> Iterator[list[str]]:
    proc, lines = _spawn_mock(*args, count=count)
    try:
        yield lines
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _control(address: str, line: str) -> str:
    host, port = address.split(":")
    with socket.create_connection((host, int(port)), timeout=5) as s:
        s.sendall(line.encode() + b"\n")
        return s.makefile().readline().strip()


@pytest.mark.parametrize("transport", ["--pty", "--tcp"])
def test_separate_process_serves_info_and_read(capsys, transport: str) -> None:
    args = [transport] + (["127.0.0.1:0"] if transport == "--tcp" else []) + \
        ["mock://?profile=ideal&heading_deg=30"]
    with mock_process(*args) as lines:
        port, control = lines
        assert control.startswith("control: 127.0.0.1:")
        if transport == "--tcp":
            assert port.startswith("socket://127.0.0.1:")
        else:
            assert port.startswith("/dev/")
        code, out, err = run(capsys, "--port", port, "info", "--json")
        assert code == 0, err
        assert json.loads(out)["adc_bits"] == 24
        code, out, err = run(capsys, "--port", port, "read", "--json")
        assert code == 0, err
        first = json.loads(out)["axes"]
        assert first["x"]["field_a_per_m"] == pytest.approx(48 * 0.390731 * 0.866025, abs=0.01)
        address = control.split(" ", 1)[1]
        assert _control(address, "set heading_deg 90") == "ok"
        code, out, err = run(capsys, "--port", port, "read", "--json")
        assert code == 0, err
        turned = json.loads(out)["axes"]
        assert turned["x"]["field_a_per_m"] == pytest.approx(0.0, abs=0.01)
        assert turned["y"]["field_a_per_m"] == pytest.approx(-48 * 0.390731, abs=0.01)
        assert _control(address, "set heading_deg north").startswith("error")
        truth = json.loads(_control(address, "truth")[3:])
        assert truth["heading_deg"] == 90.0


def test_mock_describe_prints_the_true_parameters(capsys) -> None:
    code, out, _ = run(capsys, "mock", "--describe", "mock://?profile=worst&seed=3", "--json")
    assert code == 0
    truth = json.loads(out)
    assert abs(truth["beta_deg"]) == 2.0


def test_mock_keys_json_lists_every_key_with_the_readmes_defaults(capsys) -> None:
    code, out, err = run(capsys, "mock", "--keys", "--json")
    assert code == 0, err
    keys = {k["name"]: k for k in json.loads(out)["keys"]}  # one JSON object (it printed the table before)
    # README, "The simulated board": a 16-bit ADC, noise 0.02 A/m RMS; beta is drawn per board from the seed
    assert keys["adc_bits"]["default"] == 16 and keys["noise_a_per_m"]["default"] == 0.02
    assert keys["beta_deg"]["default"] is None and keys["beta_deg"]["type"] == "float"
    refused = []
    for name, k in keys.items():  # every listed default is one the simulator takes back
        if k["type"] in ("int", "float") and k["default"] is not None:
            code, _, err = run(capsys, "mock", "--describe", f"mock://?{name}={k['default']}", "--json")
            if code != 0 and "link only" not in err:  # an I2C key on mock:// is refused as such
                refused.append(err)
    assert not refused, refused


# --- bad input: one line on stderr, a non-zero exit, no traceback ------------------------------

def _one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("argv, code, fragment", [
    (["info", "--port", "/dev/ttyNOPE-compass"], EXIT_LINK, "no such device"),
    (["info", "--port", "mock://?noise_a_per_m=loud"], EXIT_USAGE, "noise_a_per_m='loud' is not a number"),
    (["info", "--port", "mock://?profile=nowhere.toml"], EXIT_USAGE, "neither a built-in"),
    (["info", "--port", "mock://?nose_a_per_m=1"], EXIT_USAGE, "did you mean noise_a_per_m"),
    (["info", "--port", "bogus://x"], EXIT_USAGE, "unknown scheme 'bogus://'"),
    (["read", "--port", "mock://", "--averaging", "0"], EXIT_USAGE, "--averaging 0"),
    (["read", "--port", "mock://", "--averaging", "many"], EXIT_USAGE, "invalid int value"),
    (["info", "--port", "mock://", "--timeout", "-1"], EXIT_USAGE, "--timeout"),
    (["nonsense"], EXIT_USAGE, "invalid choice"),
    (["mock", "--tcp", "10.0.0.1:5000"], EXIT_USAGE, "loopback only"),
    (["mock", "--tcp", "nonsense"], EXIT_USAGE, "HOST:PORT"),
])
def test_bad_input_gets_one_clear_line(capsys, argv: list[str], code: int, fragment: str) -> None:
    got, _, err = run(capsys, *argv)
    assert got == code
    assert fragment in _one_line_error(err)


def test_no_port_lists_ports_and_shows_the_mock_form(capsys, monkeypatch) -> None:
    monkeypatch.delenv("COMPASS_PORT", raising=False)
    code, _, err = run(capsys, "info")
    line = _one_line_error(err)
    assert code == EXIT_USAGE and "serial ports here:" in line and "mock://" in line


def test_port_where_nothing_answers_gives_up_after_its_retries(capsys) -> None:
    """Counted, not timed: what the host wrote to a silent port is one request and its four retries."""
    master, slave = os.openpty()
    try:
        path = os.ttyname(slave)
        code, _, err = run(capsys, "info", "--port", path, "--timeout", "0.1", "--reset-wait", "0")
        os.set_blocking(master, False)
        sent = b""
        while True:
            try:
                chunk = os.read(master, 4096)
            except BlockingIOError:
                break
            if not chunk:
                break
            sent += chunk
    finally:
        os.close(master)
        os.close(slave)
    assert code == EXIT_TIMEOUT
    said = re.search(r"no reply within (\d+\.\d+) s \(5 attempts\)", _one_line_error(err))
    assert said and 0.1 <= float(said[1]) <= 0.2  # --timeout, plus the command's own work time
    requests = [f for f in FrameDecoder().feed(sent) if isinstance(f, Frame)]
    assert len(requests) == 5  # PROTOCOL.md §3.3 retries; the driver's default is four, so five attempts
    assert len({(f.msg_type, f.seq, f.payload) for f in requests}) == 1  # the same request each time


@contextmanager
def fake_board_server(answer) -> Iterator[str]:
    """A TCP peer that answers each request frame with ``answer(frame)`` bytes."""
    server = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()

    def serve() -> None:
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except OSError:
                continue
            decoder = FrameDecoder()
            conn.settimeout(0.2)
            with conn:
                while not stop.is_set():
                    try:
                        data = conn.recv(4096)
                    except TimeoutError:
                        continue
                    except OSError:
                        break
                    if not data:
                        break
                    for item in decoder.feed(data):
                        if isinstance(item, Frame):
                            conn.sendall(answer(item))

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield f"socket://127.0.0.1:{server.getsockname()[1]}"
    finally:
        stop.set()
        thread.join(timeout=2)
        server.close()


def test_garbage_on_the_line_is_a_protocol_error(capsys) -> None:
    with fake_board_server(lambda frame: bytes(range(1, 200)) + b"\x00") as port:
        code, _, err = run(capsys, "info", "--port", port, "--timeout", "0.1")
    assert code == EXIT_PROTOCOL
    assert "damaged or foreign" in _one_line_error(err)


def test_error_reply_is_reported_with_its_code(capsys) -> None:
    def busy(frame: Frame) -> bytes:
        return m.encode_message(m.ErrorReply(frame.msg_type, m.ErrorCode.BUSY, 0), frame.seq)

    with fake_board_server(busy) as port:
        code, _, err = run(capsys, "info", "--port", port)
    assert code == EXIT_DEVICE
    line = _one_line_error(err)
    assert "BUSY" in line and "PING" in line and port in line


@pytest.mark.parametrize("heading", [0.0, 33.3, 90.0, 141.0, 180.0, 222.2, 270.0, 301.5, 359.96])
def test_heading_on_an_ideal_board_within_0_05_deg(capsys, heading: float) -> None:
    code, out, err = run(capsys, "heading", "--port", f"mock://?profile=ideal&heading_deg={heading}",
                         "--count", "3", "--json", "--interval", "0")
    assert code == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == 3
    for reading in lines:
        assert abs((reading["heading_deg"] - heading + 180) % 360 - 180) < 0.05
        assert reading["segment"] in ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
        assert reading["calibration"] == "none"


def test_heading_no_flip_carries_the_offset_flip_does_not(capsys) -> None:
    url = "mock://?profile=typical&seed=21&heading_deg=100&hard_iron_tol_pct=0&soft_iron_tol_pct=0&beta_tol_deg=0"
    from mocks import simulation_for_url
    sim = simulation_for_url(url)
    true, sensed = oracle.true_board(sim), oracle.field_along_sensors(sim)
    code, out, err = run(capsys, "info", "--port", url, "--json")
    assert code == 0, err
    nominal = oracle.Board.nominal(json.loads(out))
    results = {}
    modes = {}
    for name, flags in (("open", ["--open-loop"]), ("no_flip", ["--no-flip"]), ("feedback", [])):
        code, out, err = run(capsys, "heading", "--port", url, "--count", "1", "--json", *flags)
        assert code == 0, err
        results[name] = json.loads(out)["field_a_per_m"]
        modes[name] = json.loads(out)["mode"]
    assert modes == {"open": "open_loop", "no_flip": "open_loop", "feedback": "feedback"}
    for i in range(2):
        field = oracle.host_field_a_per_m(true, nominal, i, sensed[i])
        offset_a_per_m = true.offset_codes(i) / nominal.codes_per_a_per_m(i)  # without flips the offset stays
        assert abs(offset_a_per_m) > 1.0  # typical offsets are tens of A/m: the test can tell them apart
        assert results["open"][i] == pytest.approx(field, abs=0.05)
        assert results["no_flip"][i] == pytest.approx(field + offset_a_per_m, abs=0.05)
        assert results["feedback"][i] == pytest.approx(sensed[i], abs=0.01)


def test_heading_tilt_compensated_on_a_three_axis_board(capsys) -> None:
    url = "mock://?profile=ideal&axes=xyz&accelerometer=1&heading_deg=250&pitch_deg=-35&roll_deg=50"
    code, out, err = run(capsys, "heading", "--port", url, "--count", "1", "--json")
    assert code == 0, err
    reading = json.loads(out)
    assert reading["tilt_compensated"] is True
    assert reading["heading_deg"] == pytest.approx(250.0, abs=0.1)
    assert reading["pitch_deg"] == pytest.approx(-35.0, abs=0.05)


def test_heading_bad_count(capsys) -> None:
    code, _, err = run(capsys, "heading", "--port", "mock://", "--count", "0")
    assert code == EXIT_USAGE and "--count 0" in _one_line_error(err)
