"""The I2C-over-TCP link (PROTOCOL.md §7.7) against small servers written here from the section's text:
port strings, the greeting, NACKs retried by the I2C link above, deadlines on a silent server, and the
one exception tree (exit codes 2, 3, 4) for everything that goes wrong."""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest

from drivers import CompassTimeoutError, LinkError, PortNotFoundError, PortSpecError
from drivers.i2c_link import I2CLink
from drivers.i2c_tcp_link import TcpI2CBus, parse_i2c_tcp_port
from firmware_protocol import registers as r
from firmware_protocol.clock import SystemClock


@contextmanager
def server(handle: Callable[[socket.socket], None]) -> Iterator[int]:
    """A one-connection TCP server on a free loopback port running ``handle``; yields the port number."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)

    def run() -> None:
        conn, _ = listener.accept()
        with conn:
            try:
                handle(conn)
            except OSError:
                pass

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield listener.getsockname()[1]
    finally:
        listener.close()
        thread.join(timeout=5)


def lines(conn: socket.socket) -> Iterator[str]:
    buffer = b""
    while True:
        while b"\n" not in buffer:
            chunk = conn.recv(4096)
            if not chunk:
                return
            buffer += chunk
        raw, _, buffer = buffer.partition(b"\n")
        yield raw.decode()


def who_am_i_target(nacks_first: int = 0) -> tuple[Callable[[socket.socket], None], list[str]]:
    """A target at 0x2C with one register, WHO_AM_I, answered as §7.2 frames it (data then PEC)."""
    seen: list[str] = []

    def handle(conn: socket.socket) -> None:
        conn.sendall(b"kmz-i2c 1\n")
        nacked = 0
        for line in lines(conn):
            seen.append(line)
            op, addr, *rest = line.split()
            if int(addr, 16) != 0x2C or nacked < nacks_first:
                nacked += 1
                conn.sendall(b"N\n")
            elif op == "R" and int(rest[0], 16) == r.Reg.WHO_AM_I:
                data = bytes([0xC5])  # §7.2: WHO_AM_I reads 0xC5
                wire = data + bytes([r.crc8_smbus(bytes([0x2C << 1, r.Reg.WHO_AM_I, 0x2C << 1 | 1]) + data)])
                conn.sendall(b"D " + wire[: int(rest[1])].hex().encode() + b"\n")
            else:
                conn.sendall(b"N\n")

    return handle, seen


def test_port_strings() -> None:
    assert parse_i2c_tcp_port("i2c-tcp://127.0.0.1:4520") == ("127.0.0.1", 4520, 0x2C)
    assert parse_i2c_tcp_port("I2C-TCP://bench-pi:4520?address=0x2d") == ("bench-pi", 4520, 0x2D)
    assert parse_i2c_tcp_port("i2c-tcp://[::1]:7?address=44") == ("::1", 7, 44)
    for bad, says in [("i2c-tcp://127.0.0.1", "HOST:PORT"), ("i2c-tcp://:4520", "HOST:PORT"),
                      ("i2c-tcp://h:99999", "HOST:PORT"), ("i2c-tcp://h:1/x", "no path"),
                      ("i2c-tcp://h:1?adress=0x2c", "unknown option 'adress=0x2c'"),
                      ("i2c-tcp://h:1?address=0x05", "outside the 7-bit range")]:
        with pytest.raises(PortSpecError, match=says) as caught:
            parse_i2c_tcp_port(bad)
        assert caught.value.exit_code == 2


def test_a_register_read_goes_through_and_a_nack_is_retried_by_the_link_above() -> None:
    handle, seen = who_am_i_target(nacks_first=2)
    with server(handle) as number:
        bus = TcpI2CBus("127.0.0.1", number, port="t")
        link = I2CLink("t", bus, 0x2C, SystemClock())
        assert link.read(r.Reg.WHO_AM_I) == b"\xc5"
        assert link.nacks == 2 and link.retries == 2
        bus.close()
    assert seen == ["R 2c 00 2"] * 3  # address and register in hex, the byte count (data + PEC) in decimal


def test_a_target_that_is_not_there_is_a_nack_error_naming_the_address() -> None:
    handle, _ = who_am_i_target()
    with server(handle) as number:
        bus = TcpI2CBus("127.0.0.1", number, port="t")
        with pytest.raises(LinkError, match="no acknowledge from 0x2D"):
            I2CLink("t", bus, 0x2D, SystemClock(), attempts=2).read(r.Reg.WHO_AM_I)
        bus.close()


def test_nothing_listening_is_port_not_found() -> None:
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    number = probe.getsockname()[1]
    probe.close()  # a port nobody listens on
    with pytest.raises(PortNotFoundError, match="nothing listens") as caught:
        TcpI2CBus("127.0.0.1", number, port="t")
    assert caught.value.exit_code == 3


def test_a_silent_server_is_a_timeout_not_a_hang() -> None:
    gate = threading.Event()
    with server(lambda conn: gate.wait(5)) as number:
        with pytest.raises(CompassTimeoutError, match="no answer to the greeting within 0.2 s") as caught:
            TcpI2CBus("127.0.0.1", number, port="t", reply_timeout_s=0.2)
        gate.set()
    assert caught.value.exit_code == 4


def test_a_server_that_stops_answering_mid_session_is_a_timeout() -> None:
    gate = threading.Event()

    def handle(conn: socket.socket) -> None:
        conn.sendall(b"kmz-i2c 1\n")
        gate.wait(5)

    with server(handle) as number:
        bus = TcpI2CBus("127.0.0.1", number, port="t", reply_timeout_s=0.2)
        with pytest.raises(CompassTimeoutError, match="no answer to a register read"):
            I2CLink("t", bus, 0x2C, SystemClock()).read(r.Reg.WHO_AM_I)
        gate.set()
        bus.close()


@pytest.mark.parametrize("said, error", [
    (b"SSH-2.0-OpenSSH_9.2\r\n", "not an I2C-over-TCP server .*'SSH-2.0-OpenSSH_9.2'"),
    (b"E the board is in use by another host\n", "refused the connection: the board is in use by another host"),
])
def test_a_server_of_another_kind_is_named(said: bytes, error: str) -> None:
    with server(lambda conn: conn.sendall(said)) as number:
        with pytest.raises(LinkError, match=error):
            TcpI2CBus("127.0.0.1", number, port="t")


def test_a_hang_up_during_a_transfer_is_a_link_error_quoting_the_server() -> None:
    def handle(conn: socket.socket) -> None:
        conn.sendall(b"kmz-i2c 1\n")
        next(lines(conn))
        conn.sendall(b"shutting down")

    with server(handle) as number:
        bus = TcpI2CBus("127.0.0.1", number, port="t")
        with pytest.raises(LinkError, match="closed the connection .*'shutting down'"):
            I2CLink("t", bus, 0x2C, SystemClock()).read(r.Reg.WHO_AM_I)
        bus.close()


def test_a_malformed_data_answer_is_a_link_error() -> None:
    def handle(conn: socket.socket) -> None:
        conn.sendall(b"kmz-i2c 1\n")
        next(lines(conn))
        conn.sendall(b"D zz\n")

    with server(handle) as number:
        bus = TcpI2CBus("127.0.0.1", number, port="t")
        with pytest.raises(LinkError, match="answered 'D zz'"):
            I2CLink("t", bus, 0x2C, SystemClock()).read(r.Reg.WHO_AM_I)
        bus.close()
