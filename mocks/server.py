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
from collections.abc import Callable
from typing import TextIO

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
              stop: list[bool], tick: Callable[[], None] | None = None,
              backlog: Callable[[], bool] | None = None) -> None:
    while not stop[0]:
        due = board.next_output_time()
        now = board.clock.monotonic()
        wake = IDLE_WAKE_S if tick is None else 0.005
        timeout = wake if due is None else min(wake, max(0.0, due - now))
        for key, mask in selector.select(timeout):
            key.data(mask)
        if tick is not None:
            tick()
        if backlog is not None and backlog():
            continue  # the host is not reading: leave the bytes in the board, whose buffer then fills
        out = board.read_output()
        if out:
            send(out)


def _announce(out: TextIO, port: str, control: tuple, extra: list[tuple[str, str]] = ()) -> None:
    out.write(f"{port}\n")
    out.write(f"control: {control[0]}:{control[1]}\n")
    for name, address in extra:
        out.write(f"{name}: {address}\n")
    out.flush()


def _install_stop() -> list[bool]:
    stop = [False]

    def handler(signum: int, frame: object) -> None:
        stop[0] = True

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


class _Pty:
    """A pseudo-terminal in raw mode whose master side a simulated device serves."""

    def __init__(self, receive: Callable[[bytes], None], limit: int) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no newline translation: a binary line
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)  # the slave fd stays open: the master never reads EIO on host close
        self.receive = receive
        self.limit = limit
        self.pending = bytearray()

    def on_readable(self, _mask: int) -> None:
        try:
            data = os.read(self.master, 65536)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EIO):
                return
            raise
        self.receive(data)

    def send(self, data: bytes) -> None:
        self.pending.extend(data)
        while self.pending:
            try:
                written = os.write(self.master, self.pending)
            except OSError as exc:
                if exc.errno == errno.EAGAIN:
                    # the host is not reading: like a UART, the bytes wait (bounded by the device's buffer)
                    if len(self.pending) > self.limit:
                        del self.pending[: len(self.pending) - self.limit]
                    return
                raise
            del self.pending[:written]

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)


def serve_pty(board: SimulatedBoard, out: TextIO = sys.stdout, grbl=None) -> None:
    """Serve ``board`` on a pty (and a GRBL simulator turning it on a second pty, if given)."""
    selector = selectors.SelectSelector()  # select() takes microsecond timeouts; epoll rounds up to 1 ms
    device = _Pty(board.receive, board.tx_buffer_bytes)
    control = _ControlClients(selector, board)
    selector.register(device.master, selectors.EVENT_READ, device.on_readable)
    extra: list[tuple[str, str]] = []
    grbl_pty = None
    if grbl is not None:
        board.turntable_motion_s = lambda: grbl.motion_s_total  # for the control endpoint's stats
        grbl_pty = _Pty(grbl.receive, 65536)
        selector.register(grbl_pty.master, selectors.EVENT_READ, grbl_pty.on_readable)
        extra.append(("grbl", grbl_pty.path))
    stop = _install_stop()
    _announce(out, device.path, control.address, extra)

    def send(data: bytes) -> None:
        device.send(data)

    def tick() -> None:
        if grbl is not None and grbl_pty is not None:
            reply = grbl.read_output()
            if reply:
                grbl_pty.send(reply)

    def backlog() -> bool:
        if device.pending:
            device.send(b"")  # try to move what waits
        return bool(device.pending)

    try:
        _run_loop(board, selector, send, stop, tick, backlog)
    finally:
        device.close()
        if grbl_pty is not None:
            grbl_pty.close()


def serve_tcp(board: SimulatedBoard, host: str, port: int, out: TextIO = sys.stdout) -> None:
    selector = selectors.SelectSelector()  # select() takes microsecond timeouts; epoll rounds up to 1 ms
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
