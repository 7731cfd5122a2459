"""The simulated board as a separate process, on a pseudo-terminal or a loopback TCP port.

`compass-bench mock --pty` / `--tcp HOST:PORT` land here. The first stdout line is the
port string to pass to --port; each further line is ``NAME: ADDRESS`` (the control
endpoint); then the process serves until it is killed.
"""

from __future__ import annotations

import errno
import os
import selectors
import signal
import socket
import sys
import tty
from typing import Callable, TextIO

from .control import execute
from .firmware import SimulatedBoard

IDLE_WAKE_S = 0.05


class _ControlClients:
    """Line-based control connections on loopback TCP."""

    def __init__(self, selector: selectors.BaseSelector, board: SimulatedBoard, host: str = "127.0.0.1") -> None:
        self.board = board
        self.selector = selector
        self.listener = socket.create_server((host, 0))
        self.listener.setblocking(False)
        self.address = self.listener.getsockname()
        self.buffers: dict[socket.socket, bytearray] = {}
        selector.register(self.listener, selectors.EVENT_READ, self._accept)

    def _accept(self, _mask: int) -> None:
        conn, _ = self.listener.accept()
        conn.setblocking(True)
        self.buffers[conn] = bytearray()
        self.selector.register(conn, selectors.EVENT_READ, lambda mask, c=conn: self._read(c))

    def _read(self, conn: socket.socket) -> None:
        try:
            data = conn.recv(4096)
        except OSError:
            data = b""
        if not data:
            self._drop(conn)
            return
        buffer = self.buffers[conn]
        buffer += data
        if len(buffer) > 65536:
            self._drop(conn)
            return
        while b"\n" in buffer:
            line, _, rest = bytes(buffer).partition(b"\n")
            buffer[:] = rest
            answer = execute(self.board, line.decode("utf-8", "replace"))
            try:
                conn.sendall(answer.encode() + b"\n")
            except OSError:
                self._drop(conn)
                return

    def _drop(self, conn: socket.socket) -> None:
        self.selector.unregister(conn)
        self.buffers.pop(conn, None)
        conn.close()


def _run_loop(board: SimulatedBoard, selector: selectors.BaseSelector, send: Callable[[bytes], None],
              stop: list[bool]) -> None:
    while not stop[0]:
        due = board.next_output_time()
        now = board.clock.monotonic()
        timeout = IDLE_WAKE_S if due is None else min(IDLE_WAKE_S, max(0.0, due - now))
        for key, mask in selector.select(timeout):
            key.data(mask)
        out = board.read_output()
        if out:
            send(out)


def _announce(out: TextIO, port: str, control: tuple) -> None:
    out.write(f"{port}\n")
    out.write(f"control: {control[0]}:{control[1]}\n")
    out.flush()


def _install_stop() -> list[bool]:
    stop = [False]

    def handler(signum: int, frame: object) -> None:
        stop[0] = True

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def serve_pty(board: SimulatedBoard, out: TextIO = sys.stdout) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no newline translation: a binary line
    os.set_blocking(master, False)
    path = os.ttyname(slave)  # the slave fd stays open, so the master never reads EIO when the host closes
    selector = selectors.DefaultSelector()
    control = _ControlClients(selector, board)
    pending = bytearray()

    def on_master(_mask: int) -> None:
        try:
            data = os.read(master, 65536)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EIO):
                return
            raise
        board.receive(data)

    def send(data: bytes) -> None:
        pending.extend(data)
        while pending:
            try:
                written = os.write(master, pending)
            except OSError as exc:
                if exc.errno == errno.EAGAIN:
                    # the host is not reading: like a UART, the bytes wait (bounded by the board's buffer)
                    if len(pending) > board.tx_buffer_bytes:
                        del pending[: len(pending) - board.tx_buffer_bytes]
                    return
                raise
            del pending[:written]

    selector.register(master, selectors.EVENT_READ, on_master)
    stop = _install_stop()
    _announce(out, path, control.address)
    try:
        _run_loop(board, selector, send, stop)
    finally:
        os.close(master)
        os.close(slave)


def serve_tcp(board: SimulatedBoard, host: str, port: int, out: TextIO = sys.stdout) -> None:
    selector = selectors.DefaultSelector()
    listener = socket.create_server((host, port))
    listener.setblocking(False)
    control = _ControlClients(selector, board, host=host)
    client: list[socket.socket | None] = [None]

    def on_client(_mask: int) -> None:
        conn = client[0]
        assert conn is not None
        try:
            data = conn.recv(65536)
        except OSError:
            data = b""
        if not data:
            selector.unregister(conn)
            conn.close()
            client[0] = None
            return
        board.receive(data)

    def on_accept(_mask: int) -> None:
        conn, _ = listener.accept()
        if client[0] is not None:  # one host at a time, as on a serial line: the newer one wins
            selector.unregister(client[0])
            client[0].close()
        conn.setblocking(True)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client[0] = conn
        selector.register(conn, selectors.EVENT_READ, on_client)

    def send(data: bytes) -> None:
        conn = client[0]
        if conn is None:
            return  # nobody listening: the bytes go nowhere, as on an unplugged line
        try:
            conn.sendall(data)
        except OSError:
            pass

    selector.register(listener, selectors.EVENT_READ, on_accept)
    stop = _install_stop()
    bound = listener.getsockname()
    _announce(out, f"socket://{bound[0]}:{bound[1]}", control.address)
    try:
        _run_loop(board, selector, send, stop)
    finally:
        listener.close()
