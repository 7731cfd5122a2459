"""The simulated board as a separate process, on a pseudo-terminal or a loopback TCP port.

`compass-bench mock --pty` / `--tcp HOST:PORT` land here. The first stdout line is the
port string to pass to --port; each further line is ``NAME: ADDRESS`` (the control
endpoint); then the process serves until it is killed.
"""

from __future__ import annotations

import errno
import fcntl
import os
import selectors
import signal
import socket
import struct
import sys
import termios
import time
import tty
from collections.abc import Callable, Sequence
from typing import Any, TextIO

from .control import execute
from .firmware import SimulatedBoard

IDLE_WAKE_S = 0.05


MAX_CONTROL_CLIENTS = 16
CONTROL_OUT_LIMIT = 256 * 1024  # answers held for a control client that does not read; beyond: dropped
CONTROL_LINE_LIMIT = 65536
LINES_PER_READ = 64  # a client sending a flood of lines cannot hold the board: the rest waits a turn


def loopback_address(host: str, port: int = 0) -> tuple[int, str]:
    """(family, address) of ``host`` resolved; ValueError unless every address it names is loopback."""
    import ipaddress
    name = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        infos = socket.getaddrinfo(name, port, type=socket.SOCK_STREAM, flags=socket.AI_NUMERICHOST)
    except socket.gaierror:
        if name != "localhost":  # a name: only localhost, whose address is then checked like any other
            raise ValueError(f"{host!r}: the simulator serves on loopback only (127.0.0.1, ::1 or localhost)") \
                from None
        try:
            infos = socket.getaddrinfo(name, port, type=socket.SOCK_STREAM)
        except socket.gaierror as exc:
            raise ValueError(f"{host!r}: cannot resolve: {exc}") from None
    for _family, _, _, _, sockaddr in infos:
        address = str(sockaddr[0]).split("%", 1)[0]
        if not ipaddress.ip_address(address).is_loopback:
            raise ValueError(f"{host!r} is {address}: the simulator serves on loopback only (127.0.0.1, ::1)")
    family, _, _, _, sockaddr = infos[0]
    return family, str(sockaddr[0])


def _listen(host: str, port: int) -> socket.socket:
    family, address = loopback_address(host, port)
    listener = socket.create_server((address, port), family=family)
    listener.setblocking(False)
    return listener


def format_address(address: tuple[Any, ...]) -> str:
    host, port = address[0], address[1]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _answer(board: SimulatedBoard, line: str) -> str:
    """One control line's answer; whatever goes wrong inside is an ``error`` line, the board lives on."""
    try:
        return execute(board, line)
    except Exception as exc:  # noqa: BLE001 - a control client must never stop the board
        return f"error {type(exc).__name__}: {exc}".replace("\n", " ")


class _ControlClient:
    def __init__(self, conn: socket.socket) -> None:
        self.conn = conn
        self.inbox = bytearray()
        self.outbox = bytearray()
        self.writing = False
        self.heard = time.monotonic()  # the last byte from it (PROTOCOL.md 8: silent 10 s, it is closed)


class _ControlClients:
    """Line-based control connections on loopback TCP.

    At most MAX_CONTROL_CLIENTS at once (the next one is told so and closed); every socket is
    non-blocking, each client's unsent answers are bounded (a client that does not read is
    dropped), and an exception in a handler becomes an ``error`` answer.
    """

    def __init__(self, selector: selectors.BaseSelector, board: SimulatedBoard, host: str = "127.0.0.1") -> None:
        self.board = board
        self.selector = selector
        self.listener = _listen(host, 0)
        self.address = self.listener.getsockname()
        self.clients: dict[socket.socket, _ControlClient] = {}
        self.idle_s = float(board.config.get("control_idle_s", 10.0))
        selector.register(self.listener, selectors.EVENT_READ, self._accept)

    def expire_idle(self) -> None:
        """PROTOCOL.md 8 (R8-idle): a connection silent for idle_s is told so in one line and closed."""
        now = time.monotonic()
        for client in list(self.clients.values()):
            if now - client.heard >= self.idle_s:
                try:
                    client.conn.send(f"error idle for {self.idle_s:g} s: connection closed\n".encode())
                except OSError:
                    pass
                self._drop(client)

    def _accept(self, _mask: int) -> None:
        try:
            conn, _ = self.listener.accept()
        except OSError:  # the client gave up, or no descriptor left: the endpoint itself goes on
            return
        conn.setblocking(False)
        if len(self.clients) >= MAX_CONTROL_CLIENTS:
            self._reap()
        if len(self.clients) >= MAX_CONTROL_CLIENTS:
            try:
                conn.send(f"error busy: {MAX_CONTROL_CLIENTS} control clients are connected already; close one "
                          f"and retry\n".encode())
            except OSError:
                pass
            conn.close()
            return
        client = _ControlClient(conn)
        self.clients[conn] = client
        self.selector.register(conn, selectors.EVENT_READ, lambda mask, c=client: self._event(c, mask))

    def _reap(self) -> None:
        """Drop clients that have closed but whose close this loop has not seen yet."""
        for client in list(self.clients.values()):
            try:
                if client.conn.recv(1, socket.MSG_PEEK) == b"":
                    self._drop(client)
            except BlockingIOError:
                pass
            except OSError:
                self._drop(client)

    def _event(self, client: _ControlClient, mask: int) -> None:
        if mask & selectors.EVENT_WRITE:
            self._flush(client)
        if client.conn not in self.clients:
            return
        if mask & selectors.EVENT_READ:
            self._read(client)
        elif b"\n" in client.inbox:
            self._serve(client)  # lines held back by LINES_PER_READ

    def _read(self, client: _ControlClient) -> None:
        try:
            data = client.conn.recv(4096)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._drop(client)
            return
        client.heard = time.monotonic()
        client.inbox += data
        self._serve(client)

    def _serve(self, client: _ControlClient) -> None:
        served = 0
        while b"\n" in client.inbox and served < LINES_PER_READ:
            line, _, rest = bytes(client.inbox).partition(b"\n")
            client.inbox[:] = rest
            client.outbox += _answer(self.board, line.decode("utf-8", "replace")).encode() + b"\n"
            served += 1
        if len(client.inbox) > CONTROL_LINE_LIMIT:
            self._drop(client)
            return
        self._flush(client)

    def _flush(self, client: _ControlClient) -> None:
        while client.outbox:
            try:
                sent = client.conn.send(client.outbox)
            except BlockingIOError:
                break
            except OSError:
                self._drop(client)
                return
            del client.outbox[:sent]
        if len(client.outbox) > CONTROL_OUT_LIMIT:
            self._drop(client)  # it sends and never reads: it does not get to hold the board
            return
        want_write = bool(client.outbox) or b"\n" in client.inbox
        if want_write != client.writing:
            client.writing = want_write
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
            self.selector.modify(client.conn, events, lambda mask, c=client: self._event(c, mask))

    def _drop(self, client: _ControlClient) -> None:
        if self.clients.pop(client.conn, None) is None:
            return
        try:
            self.selector.unregister(client.conn)
        except (KeyError, ValueError):
            pass
        client.conn.close()

    def close(self) -> None:
        for client in list(self.clients.values()):
            self._drop(client)
        self.listener.close()


def _run_loop(board: SimulatedBoard, selector: selectors.BaseSelector, send: Callable[[bytes], None],
              stop: list[bool], tick: Callable[[], None] | None = None,
              backlog: Callable[[], bool] | None = None, idle: Callable[[], None] | None = None) -> None:
    while not stop[0]:
        if idle is not None:
            idle()
        due = board.next_output_time()
        now = board.clock.monotonic()
        wake = IDLE_WAKE_S if tick is None else 0.005
        timeout = wake if due is None else min(wake, max(0.0, due - now))
        for key, mask in selector.select(timeout):
            try:
                key.data(mask)
            except Exception as exc:  # noqa: BLE001 - nothing a client sends may stop the simulated board
                sys.stderr.write(f"mock: {type(exc).__name__}: {exc} (the board goes on)\n")
        if tick is not None:
            tick()
        if backlog is not None and backlog():
            continue  # the host is not reading: leave the bytes in the board, whose buffer then fills
        out = board.read_output()
        if out:
            send(out)


def _announce(out: TextIO, port: str, control: tuple[str, int], extra: Sequence[tuple[str, str]] = ()) -> None:
    out.write(f"{port}\n")
    out.write(f"control: {format_address(control)}\n")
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

    def __init__(self, receive: Callable[[bytes], None], limit: int,
                 on_open: Callable[[], None] | None = None) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no newline translation: a binary line
        os.set_blocking(self.master, False)
        self.on_open = on_open
        if on_open is not None:
            # packet mode: the master also learns of the host's tcflush, which pyserial's open() does:
            # the moment a DTR line would reset an Arduino
            fcntl.ioctl(self.master, termios.TIOCPKT, struct.pack("i", 1))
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
        if self.on_open is not None:
            if data[:1] != b"\x00":
                if data and data[0] & 0x03:  # TIOCPKT_FLUSHREAD / FLUSHWRITE
                    self.on_open()
                return
            data = data[1:]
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
    selector = _selector()
    device = _Pty(board.receive, board.tx_buffer_bytes)
    control = _ControlClients(selector, board)
    selector.register(device.master, selectors.EVENT_READ, device.on_readable)
    extra: list[tuple[str, str]] = []
    grbl_pty = None
    if grbl is not None:
        board.turntable_motion_s = lambda: grbl.motion_s_total  # for the control endpoint's stats
        board.grbl = grbl  # the control endpoint's `grbl ...` commands
        grbl_pty = _Pty(grbl.receive, 65536, on_open=grbl.port_opened)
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
        _run_loop(board, selector, send, stop, tick, backlog, control.expire_idle)
    finally:
        device.close()
        if grbl_pty is not None:
            grbl_pty.close()


def _selector() -> selectors.BaseSelector:
    """poll(): no limit on descriptor numbers (select() fails past 1023); millisecond timeouts are enough."""
    return selectors.PollSelector() if hasattr(selectors, "PollSelector") else selectors.DefaultSelector()


class _TcpHost:
    """The one host connection of ``mock --tcp``: a serial line has one host at a time.

    A second connection while the first is open is told the board is in use and closed; the
    first one's close or reset frees the line at once. Writes never block: bytes the host does
    not read wait, bounded like the board's transmit buffer (then the oldest are lost, as on a UART).
    """

    def __init__(self, selector: selectors.BaseSelector, board: SimulatedBoard, listener: socket.socket) -> None:
        self.selector = selector
        self.board = board
        self.listener = listener
        self.conn: socket.socket | None = None
        self.pending = bytearray()
        self.limit = board.tx_buffer_bytes
        selector.register(listener, selectors.EVENT_READ, self._accept)

    def _accept(self, _mask: int) -> None:
        try:
            conn, peer = self.listener.accept()
        except OSError:
            return
        if self.conn is not None:
            try:
                conn.setblocking(False)
                conn.send(b"error: the simulated board is in use by another host connection; "
                          b"close that one first\n")
            except OSError:
                pass
            conn.close()
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.conn = conn
        self.pending.clear()
        self.selector.register(conn, selectors.EVENT_READ, self._event)

    def _event(self, mask: int) -> None:
        if mask & selectors.EVENT_WRITE:
            self.send(b"")
        if mask & selectors.EVENT_READ and self.conn is not None:
            try:
                data = self.conn.recv(65536)
            except BlockingIOError:
                return
            except OSError:
                data = b""
            if not data:
                self._close()
                return
            self.board.receive(data)

    def _close(self) -> None:
        conn, self.conn = self.conn, None
        self.pending.clear()
        if conn is not None:
            try:
                self.selector.unregister(conn)
            except (KeyError, ValueError):
                pass
            conn.close()

    def send(self, data: bytes) -> None:
        if self.conn is None:
            return  # nobody listening: the bytes go nowhere, as on an unplugged line
        self.pending += data
        while self.pending:
            try:
                sent = self.conn.send(self.pending)
            except BlockingIOError:
                break
            except OSError:
                self._close()
                return
            del self.pending[:sent]
        if len(self.pending) > self.limit:
            del self.pending[: len(self.pending) - self.limit]
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if self.pending else 0)
        try:
            self.selector.modify(self.conn, events, self._event)
        except (KeyError, ValueError):
            pass

    def backlog(self) -> bool:
        return self.conn is not None and bool(self.pending)


def serve_tcp(board: SimulatedBoard, host: str, port: int, out: TextIO = sys.stdout) -> None:
    """Serve ``board`` on loopback TCP; ValueError if ``host`` is not a loopback address."""
    selector = _selector()
    listener = _listen(host, port)
    control = _ControlClients(selector, board, host=host)
    line = _TcpHost(selector, board, listener)
    stop = _install_stop()
    bound = listener.getsockname()
    _announce(out, f"socket://{format_address(bound)}", control.address)
    try:
        _run_loop(board, selector, line.send, stop, backlog=line.backlog, idle=control.expire_idle)
    finally:
        control.close()
        listener.close()


def serve_grbl_for(grbl: Any, remote: Any, out: TextIO = sys.stdout) -> None:
    """Serve a GRBL simulator on a pty of its own, turning a board in another simulator process.

    ``remote`` is a :class:`mocks.remote_turntable.RemoteBoard` (the board behind a control endpoint);
    the pty's path is the first stdout line. A :class:`~mocks.remote_turntable.RemoteBoardError` (that
    simulator ended) ends the loop: it propagates, so the command can say so.
    """
    selector = _selector()
    grbl_pty = _Pty(grbl.receive, 65536, on_open=grbl.port_opened)
    selector.register(grbl_pty.master, selectors.EVENT_READ, grbl_pty.on_readable)
    stop = _install_stop()
    out.write(f"{grbl_pty.path}\n")
    out.write(f"turning: {remote.address}\n")
    out.flush()
    try:
        while not stop[0]:
            # while the table turns, its angle goes out every millisecond: a sample the board takes then
            # sees an angle at most that old (plus the endpoint's latency); at rest a slower loop will do
            for key, mask in selector.select(0.001 if grbl.state != "Idle" else 0.005):
                key.data(mask)
            reply = grbl.read_output()  # services the motion: the remote board's heading follows the table
            if reply:
                grbl_pty.send(reply)
            remote.keepalive()
    finally:
        grbl_pty.close()
        remote.close()
