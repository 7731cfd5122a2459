"""The simulator's endpoints from outside (issue 18): nothing a client does stops the board."""

from __future__ import annotations

import json
import socket
import time

import pytest

from bench.cli import main
from drivers import open_board
from tests.bench.cli.test_cli import mock_process


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host.strip("[]"), int(port)


def _ask(address: tuple[str, int], line: str, timeout: float = 10.0) -> str:
    with socket.create_connection(address, timeout=timeout) as sock:
        sock.sendall(line.encode() + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    return data.decode().strip()


def _host_heading(port: str) -> float:
    with open_board(port, timeout_s=2.0) as board:
        return board.read_flipped(averaging=1).set_code[0]


@pytest.fixture(scope="module")
def tcp_mock():
    with mock_process("--tcp", "127.0.0.1:0", "mock://?profile=typical&seed=5") as lines:
        yield lines[0], _address(lines[1].split(" ", 1)[1])


def test_bad_values_are_refused_and_the_board_keeps_answering(tcp_mock) -> None:
    port, control = tcp_mock
    for line in ("field nan 0 0", "field inf 0 0", "field 1e308 0 0", "set sensitivity_scale 1e308",
                 "set sensitivity_scale nan", "set earth_field_a_per_m 1e308", "set magnet_a_per_m inf",
                 "set temperature_c 1e308", "get", "set", "\x00\xff", "field 1 2"):
        answer = _ask(control, line)
        assert answer.startswith("error"), (line, answer)
    truth = json.loads(_ask(control, "truth")[3:])
    assert all(abs(v) < 1e5 for v in truth["field_at_board_a_per_m"])
    _host_heading(port)  # the host still gets readings


def test_2000_connections_one_after_another_and_100_at_once(tcp_mock) -> None:
    port, control = tcp_mock
    for i in range(2000):
        with socket.create_connection(control, timeout=10) as sock:
            if i % 100 == 0:
                sock.sendall(b"ping\n")
                assert sock.recv(64) == b"ok pong\n"
    held = [socket.create_connection(control, timeout=10) for _ in range(100)]
    try:
        time.sleep(0.5)
        answers = []
        for sock in held:
            sock.sendall(b"ping\n")
        for sock in held:
            answers.append(sock.recv(256).decode())
        served = sum(a == "ok pong\n" for a in answers)
        refused = [a for a in answers if a.startswith("error busy")]
        assert served == 16 and len(refused) == 84, answers[:20]
        _host_heading(port)
    finally:
        for sock in held:
            sock.close()
    assert _ask(control, "ping") == "ok pong"


def test_a_client_that_never_reads_is_dropped_and_the_board_answers(tcp_mock) -> None:
    port, control = tcp_mock
    greedy = socket.create_connection(control, timeout=10)
    greedy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    greedy.setblocking(False)
    sent = 0
    dropped = False
    deadline = time.monotonic() + 30
    try:
        while time.monotonic() < deadline:
            try:
                sent += greedy.send(b"describe\n" * 512)
            except BlockingIOError:
                time.sleep(0.01)
            except OSError:
                dropped = True
                break
            if sent > 64 << 20:
                break
    finally:
        greedy.close()
    assert dropped, f"sent {sent} bytes of commands without reading and was never dropped"
    assert _ask(control, "ping") == "ok pong"
    _host_heading(port)


def test_one_host_at_a_time_and_a_closed_host_frees_the_line(tcp_mock) -> None:
    port, _ = tcp_mock
    host, _, number = port.removeprefix("socket://").rpartition(":")
    first = open_board(port, timeout_s=2.0)
    try:
        with socket.create_connection((host, int(number)), timeout=5) as second:
            assert b"in use" in second.recv(256)
        first.read_flipped(averaging=1)  # the first host kept its line
    finally:
        first.close()
    _host_heading(port)  # freed at once


def test_a_second_host_is_refused_in_one_line(tcp_mock, capsys) -> None:
    from bench.cli import main
    port, _ = tcp_mock
    first = open_board(port, timeout_s=2.0)
    try:
        code = main(["info", "--port", port, "--timeout", "1"])
    finally:
        first.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 3 and len(err) == 1, err
    assert "read failed: read failed" not in err[0], err[0]
    # the refusal line is quoted when it reached the host before the hang-up (pyserial's socket:// read
    # drops what it held when it meets the end of the connection in the same call)
    assert "in use by another host" in err[0] or err[0].endswith("socket disconnected"), err[0]


def test_ipv6_loopback_serves() -> None:
    if not socket.has_ipv6:
        pytest.skip("this machine has no IPv6")
    try:
        socket.create_server(("::1", 0), family=socket.AF_INET6).close()
    except OSError:
        pytest.skip("this machine has no ::1 (IPv6 disabled)")
    with mock_process("--tcp", "[::1]:0") as lines:
        assert lines[0].startswith("socket://[::1]:") and lines[1].startswith("control: [::1]:")
        assert _ask(_address(lines[1].split(" ", 1)[1]), "ping") == "ok pong"
        _host_heading(lines[0])


@pytest.mark.parametrize("host", ["10.0.0.1", "127.example.invalid", "0.0.0.0", "::"])
def test_only_a_loopback_address_is_served(host, capsys) -> None:
    code = main(["mock", "--tcp", f"{host}:0"])
    err = capsys.readouterr().err
    assert code == 2 and "loopback only" in err and len(err.strip().splitlines()) == 1, err


def test_mock_control_sends_lines_and_prints_answers(tcp_mock, capsys) -> None:
    port, control = tcp_mock
    address = f"{control[0]}:{control[1]}"
    assert main(["mock-control", address, "set", "heading_deg", "135;", "get", "heading_deg"]) == 0
    assert capsys.readouterr().out.splitlines() == ["ok", "ok 135.0"]
    assert main(["mock-control", address, "set", "heading_deg", "north"]) == 6
    assert capsys.readouterr().out.startswith("error")
    assert main(["mock-control", address, "set heading_deg 0"]) == 0
    capsys.readouterr()
    # a typo is answered with the closest word, for a key to set, a key to read and a command
    for line, meant in (("set heading_dge 10", "heading_deg"), ("get temprature_c", "temperature_c"),
                        ("sett heading_deg 10", "set")):
        assert main(["mock-control", address, line]) == 6
        answer = capsys.readouterr().out
        assert answer.startswith("error") and f"(did you mean {meant}" in answer, answer  # the closest first
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    unused = free.getsockname()[1]
    free.close()
    assert main(["mock-control", f"127.0.0.1:{unused}", "ping"]) == 3
    assert "cannot connect" in capsys.readouterr().err


def test_a_silent_control_connection_is_told_and_closed() -> None:
    """PROTOCOL.md 8 (R8-idle): no byte for the idle time (10 s; 0.3 s here by the control_idle_s key) and the
    endpoint sends one `error idle` line and closes; a connection that keeps talking stays open."""
    with mock_process("--tcp", "127.0.0.1:0", "mock://?profile=ideal&control_idle_s=0.3") as lines:
        address = _address(lines[1].split(" ", 1)[1])
        with socket.create_connection(address, timeout=5.0) as talker, \
                socket.create_connection(address, timeout=5.0) as silent:
            reader = talker.makefile("rb")
            started = time.monotonic()
            while time.monotonic() - started < 0.9:  # three idle times, talking every 0.1 s
                talker.sendall(b"ping\n")
                assert reader.readline().strip() == b"ok pong"
                time.sleep(0.1)
            data = b""
            while chunk := silent.recv(4096):
                data += chunk
            assert data.decode().strip() == "error idle for 0.3 s: connection closed"
            talker.sendall(b"ping\n")
            assert reader.readline().strip() == b"ok pong"
