"""The C firmware's protocol numbers come from the one Python declaration (tools/gen_c_headers.py)."""

from __future__ import annotations

import re

from firmware_protocol import messages as m
from firmware_protocol import registers as r
from tools import gen_c_headers


def test_committed_headers_are_what_the_declaration_generates() -> None:
    for name, make in gen_c_headers.HEADERS.items():
        committed = (gen_c_headers.INCLUDE / name).read_text(encoding="utf-8")
        assert committed == make(), f"{name} is out of date: run python -m tools.gen_c_headers"


def test_register_header_lists_every_register_of_protocol_section_7_3() -> None:
    text = gen_c_headers.registers_header()
    rows = re.findall(r"X\((\w+), 0x([0-9A-F]{2})u, (\d+)u, (RO|WO|RW), ([01])\)", text)
    assert {name for name, *_ in rows} == {reg.name for reg in r.Reg}
    # spot values from PROTOCOL.md §7.3 itself, not from the table that generated the header
    by_name = {name: (int(addr, 16), int(size), access) for name, addr, size, access, _ in rows}
    assert by_name["WHO_AM_I"] == (0x00, 1, "RO")
    assert by_name["CONTROL"] == (0x22, 1, "WO")
    assert by_name["LEVELS"] == (0x40, 28, "RO")  # 6 x i32, u8, u8, u16
    assert by_name["ADDRESS"] == (0x7E, 2, "WO")


def test_every_register_layout_fits_its_width() -> None:
    for spec in r.REGISTERS.values():
        assert spec.fields.size <= spec.size, spec.reg.name
        if spec.layout and not spec.variable:
            assert spec.fields.size == spec.size, spec.reg.name


def test_simulated_register_file_serves_exactly_the_declared_access() -> None:
    from mocks.i2c import bus_for_url
    bus, _ = bus_for_url("mock-i2c://")
    target = bus.target
    for reg, spec in r.REGISTERS.items():
        assert (reg in target._readers) == spec.access.readable, reg.name
        assert (reg in target._writers) == spec.access.writable, reg.name


def test_ids_header_carries_every_message_type_and_error_code() -> None:
    text = gen_c_headers.ids_header()
    for t in m.MessageType:
        assert f"X({t.name}, 0x{int(t):02X}u)" in text
    for c in m.ErrorCode:
        assert f"X({c.name}, {int(c)}u)" in text
    assert "#define KMZ_MSG_PING 0x01u" in text and "#define KMZ_ERR_STREAMING 12u" in text
