"""Driver deadlines, retries with sequence matching, stale and damaged replies: on simulated time."""

from __future__ import annotations

import pytest

from drivers import CompassTimeoutError, DeviceError, ManualClock, ProtocolError
from drivers.board import CompassBoard
from drivers.transport import FramedTransport
from firmware_protocol import messages as m
from mocks.config import parse_mock_url
from mocks.firmware import SimulatedBoard


class FaultyLink:
    """A byte link to a simulated board with a hand on the wire (a null modem with a manipulator)."""

    port = "faulty://"

    def __init__(self, clock: ManualClock, url: str = "mock://?profile=ideal") -> None:
        self.clock = clock
        self.board = SimulatedBoard(parse_mock_url(url)[1], clock=clock)
        self.drop_replies = 0  # replies swallowed before they reach the host
        self.deaf = False  # the board never hears anything
        self.prefix_garbage = b""
        self.inject_stale: bytes | None = None
        self.writes = 0

    def write(self, data: bytes) -> None:
        self.writes += 1
        if not self.deaf:
            self.board.receive(data)

    def read(self, timeout_s: float) -> bytes:
        deadline = self.clock.monotonic() + timeout_s
        while True:
            out = self.board.read_output()
            if out and self.drop_replies:
                self.drop_replies -= 1
                out = b""
            if out:
                extra = self.prefix_garbage + (self.inject_stale or b"")
                self.prefix_garbage, self.inject_stale = b"", None
                return extra + out
            due = self.board.next_output_time()
            now = self.clock.monotonic()
            if now >= deadline:
                return b""
            self.clock.sleep(min(deadline, due) - now if due is not None else deadline - now)

    def discard_input(self) -> None:
        pass

    def close(self) -> None:
        pass


def _transport(clock: ManualClock, link: FaultyLink, **kw) -> FramedTransport:
    return FramedTransport(link, clock=clock, **kw)


def test_lost_reply_is_retried_with_the_same_seq_and_not_executed_twice(clock: ManualClock) -> None:
    # PROTOCOL.md R6-host-retry R3.3-cache
    link = FaultyLink(clock)
    board = CompassBoard(_transport(clock, link, timeout_s=0.1))
    boot = link.board.boot_counter
    link.drop_replies = 1
    board.flip(m.Polarity.RESET)
    assert board.transport.stats.retries == 1
    assert link.board.polarity == m.Polarity.RESET
    # the board answered the retry from its cache: a duplicate RESET command would have rebooted it
    link.drop_replies = 1
    with pytest.raises(CompassTimeoutError):
        board.transport.request(m.Reset(), idempotent=False)
    assert link.board.boot_counter == boot + 1


def test_deadline_is_timeout_plus_work_per_attempt(clock: ManualClock) -> None:
    # PROTOCOL.md R6-host-retry
    link = FaultyLink(clock)
    board = CompassBoard(_transport(clock, link, timeout_s=0.2, retries=2))
    link.deaf = True
    start = clock.monotonic()
    with pytest.raises(CompassTimeoutError) as info:
        board.read_raw(averaging=100)
    elapsed = clock.monotonic() - start
    work = 2 * 100 * 100e-6 + 0.02  # two axes, 100 conversions of 100 us, plus the stated slack
    assert elapsed == pytest.approx(3 * (0.2 + work), rel=1e-6)
    assert link.writes == 2 + 3  # the first request's PING, identify, then three attempts
    assert "READ_RAW" in str(info.value) and "faulty://" in str(info.value)


def test_non_idempotent_request_is_not_retried(clock: ManualClock) -> None:
    link = FaultyLink(clock)
    transport = _transport(clock, link, timeout_s=0.1)
    transport.greet()  # the connection's first request (PROTOCOL.md §3.3), answered
    link.writes = 0
    link.deaf = True
    with pytest.raises(CompassTimeoutError):
        transport.request(m.CalWriteCommit(), idempotent=False)
    assert link.writes == 1


def test_stale_reply_with_another_seq_is_ignored(clock: ManualClock) -> None:
    # PROTOCOL.md R3.2-host-seq
    link = FaultyLink(clock)
    transport = _transport(clock, link)
    transport.request(m.Identify(), idempotent=True)
    # a leftover answer from an abandoned earlier request arrives first
    link.inject_stale = m.encode_message(m.ReadTemperatureReply(99_000), seq=transport._seq)
    reply = transport.request(m.ReadTemperature(), idempotent=True)
    assert reply.message == m.ReadTemperatureReply(25_000)
    assert transport.stats.stale_replies == 1


def test_garbage_before_the_reply_is_skipped(clock: ManualClock) -> None:
    link = FaultyLink(clock)
    transport = _transport(clock, link)
    link.prefix_garbage = b"\x17\x42\x00\xff\xfe\x01\x00"
    reply = transport.request(m.Ping(b"x"), idempotent=True)
    assert reply.message == m.PingReply(b"x")
    assert transport.stats.frame_errors >= 1


def test_only_garbage_is_a_protocol_error(clock: ManualClock) -> None:
    class Noise(FaultyLink):
        def read(self, timeout_s: float) -> bytes:
            self.clock.sleep(0.01)
            return b"\x13\x37\x00"

    transport = _transport(clock, Noise(clock), timeout_s=0.05, retries=0)
    with pytest.raises(ProtocolError, match="damaged or foreign"):
        transport.request(m.Identify(), idempotent=True)


def test_error_reply_becomes_a_device_error_naming_code_and_command(clock: ManualClock) -> None:
    link = FaultyLink(clock)  # ideal profile: no accelerometer
    transport = _transport(clock, link)
    with pytest.raises(DeviceError) as info:
        transport.request(m.ReadAccel(1), idempotent=True)
    assert info.value.code == m.ErrorCode.NOT_FITTED
    assert "READ_ACCEL" in str(info.value) and "NOT_FITTED" in str(info.value)


def test_board_reset_mid_session_is_detected_and_state_reapplied(clock: ManualClock) -> None:
    # PROTOCOL.md R3.5-host-reapply
    link = FaultyLink(clock, "mock://?profile=typical&noise_a_per_m=0")
    board = CompassBoard(_transport(clock, link))
    board.set_compensation(m.Axis.X, 1000)
    before = board.read_raw(averaging=4)
    # the board reboots behind the host's back (a brown-out): its DAC codes are gone
    link.board._power_up()
    after = board.read_raw(averaging=4)
    assert board.resets_detected == 1
    assert link.board.sensor.dac_codes[0] == 1000
    assert after.level_code == pytest.approx(before.level_code, abs=1.0)
    assert board.info.boot_counter == link.board.boot_counter
