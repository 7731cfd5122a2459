"""The host's side of version negotiation (PROTOCOL.md 3.4, R3.4-host-negotiates), against simulated boards that
implement 1..2 (max_payload 1024) and 2..2 (a smaller max_payload)."""

from __future__ import annotations

import pytest

import drivers.transport as transport
from drivers import ProtocolError
from tests.conftest import open_sim


def test_a_host_of_version_1_speaks_1_to_a_board_of_1_and_2(monkeypatch) -> None:
    """R3.4-host-negotiates: the first request in the host's highest version; the board's range holds it."""
    monkeypatch.setattr(transport, "PROTOCOL_VERSIONS", (1,))
    monkeypatch.setattr(transport, "HIGHEST_VERSION", 1)
    board, _ = open_sim("mock://?profile=ideal")
    with board:
        assert board.transport.version == 1 and board.info.protocol_version == 1
        board.read_raw()


def test_a_host_of_version_1_gives_up_on_a_version_2_only_board_naming_both_ranges(monkeypatch) -> None:
    """R3.4-host-negotiates: no common version: one message naming both ranges (the board's 2..2 from the detail of
    its UNSUPPORTED_VERSION, R3.4-unsupported)."""
    monkeypatch.setattr(transport, "PROTOCOL_VERSIONS", (1,))
    monkeypatch.setattr(transport, "HIGHEST_VERSION", 1)
    with pytest.raises(ProtocolError, match=r"the board speaks protocol versions 2\.\.2, this host 1\.\.1"):
        open_sim("mock://?profile=ideal&max_payload=256")


def test_a_host_of_1_and_2_speaks_2_to_a_version_2_only_board() -> None:
    board, _ = open_sim("mock://?profile=ideal&max_payload=256")
    with board:
        assert board.transport.version == 2 and board.info.max_payload == 256
