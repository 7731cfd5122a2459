"""The serial link reads what is waiting on every pyserial URL, not only on a device.

pyserial's ``in_waiting`` is a byte count on a device and on ``loop://``, but 0 or 1 on
``socket://`` (a readiness flag): a link that took it as a count read one byte per call and
fell behind any stream over TCP.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
from pathlib import Path

from drivers.serial_link import SerialLink
from tests.bench.cli.test_cli import mock_process

ROOT = Path(__file__).resolve().parents[2]


def test_loop_url_returns_everything_waiting() -> None:
    link = SerialLink("loop://")
    try:
        link.write(bytes(range(1, 201)))
        assert link.read(1.0) == bytes(range(1, 201))
        assert link.read(0.0) == b""
    finally:
        link.close()


def test_socket_url_returns_everything_waiting_in_one_read() -> None:
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    payload = bytes(range(256)) * 16  # 4 KiB, sent before the host reads
    done = threading.Event()

    def serve() -> None:
        conn, _ = server.accept()
        conn.recv(1)  # pyserial discards what arrives while it opens: send once the host asks
        conn.sendall(payload)
        done.wait(10)
        conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    link = SerialLink(f"socket://127.0.0.1:{server.getsockname()[1]}")
    try:
        link.write(b"?")
        got = b""
        reads = 0
        while len(got) < len(payload):
            chunk = link.read(5.0)
            assert chunk, "the bytes the server sent did not arrive"
            got += chunk
            reads += 1
            if len(got) < len(payload):
                done.wait(0.05)  # let the rest arrive, so one read can take all of it
        assert got == payload
        assert reads < 16  # one byte a call would take 4096 reads
    finally:
        done.set()
        link.close()
        server.close()
        thread.join(5)


def test_board_suite_stream_test_passes_over_socket() -> None:
    with mock_process("--tcp", "127.0.0.1:0", "mock://?profile=ideal") as lines:
        port = lines[0]
        assert port.startswith("socket://")
        result = subprocess.run([sys.executable, "-m", "pytest", "-q", "tests/board", "--compass-port", port,
                                 "-k", "stream_counter", "-p", "no:cacheprovider"], cwd=ROOT, capture_output=True,
                                text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "1 passed" in result.stdout
