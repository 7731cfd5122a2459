"""The I2C binding: register vectors, the fake smbus2 bus, faults, and serial/I2C equivalence."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.cli import EXIT_LINK, EXIT_USAGE, main
from drivers import ManualClock, PortSpecError
from drivers.i2c_link import I2CNackError, parse_i2c_port
from firmware_protocol import registers as r
from firmware_protocol.crc import crc16_ccitt_false
from firmware_protocol.messages import Axis, Polarity
from mocks.i2c import bus_for_url
from tests import oracle
from tests.conftest import open_sim

VECTORS = Path(__file__).parents[2] / "firmware_protocol" / "vectors"


def test_pec_is_crc8_smbus() -> None:
    assert r.crc8_smbus(b"123456789") == 0xF4  # the catalogued check value of CRC-8/SMBUS


@pytest.mark.parametrize("case", json.loads((VECTORS / "i2c.json").read_text()), ids=lambda c: c["name"])
def test_register_vectors_both_ways(case: dict) -> None:
    # PROTOCOL.md R7.2-integrity
    data, wire = bytes.fromhex(case["data"]), bytes.fromhex(case["wire"])
    if case["kind"] == "write":
        assert r.encode_write(case["address"], case["reg"], data) == wire
        assert r.decode_write(case["address"], wire) == (case["reg"], data)
    else:
        assert r.encode_read_reply(case["address"], case["reg"], data) == wire
        assert r.decode_read_reply(case["address"], case["reg"], wire, len(data)) == data


def test_every_transfer_fits_an_smbus_block() -> None:
    for reg, size in r.REGISTER_SIZES.items():
        assert r.read_length(reg, size) <= 32, reg.name
        assert len(r.encode_write(r.DEFAULT_ADDRESS, reg, bytes(size))) <= 32, reg.name


def test_single_bit_errors_and_wrong_address_are_caught() -> None:
    # PROTOCOL.md R7.2-integrity
    wire = r.encode_read_reply(0x2C, r.Reg.LEVELS, bytes(range(28)))
    for bit in range(len(wire) * 8):
        damaged = bytearray(wire)
        damaged[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(r.IntegrityError):
            r.decode_read_reply(0x2C, r.Reg.LEVELS, bytes(damaged), 28)
    with pytest.raises(r.IntegrityError):
        r.decode_read_reply(0x2D, r.Reg.LEVELS, wire, 28)  # the PEC covers the address


def test_port_strings() -> None:
    assert parse_i2c_port("i2c:1:0x2c") == (1, 0x2C)
    assert parse_i2c_port("i2c:3") == (3, r.DEFAULT_ADDRESS)
    assert parse_i2c_port("i2c:0:45") == (0, 45)
    for bad in ("i2c:", "i2c:a:0x2c", "i2c:1:0x99", "i2c:1:zz", "i2c:1:2:3"):
        with pytest.raises(PortSpecError):
            parse_i2c_port(bad)


def test_fake_bus_enforces_the_smbus_block_limit() -> None:
    bus, address = bus_for_url("mock-i2c://?profile=ideal")
    assert bus.read_i2c_block_data(address, r.Reg.WHO_AM_I, 2)[0] == r.WHO_AM_I_VALUE
    with pytest.raises(ValueError, match="32"):
        bus.read_i2c_block_data(address, r.Reg.LEVELS, 33)
    with pytest.raises(ValueError, match="32"):
        bus.write_i2c_block_data(address, r.Reg.CAL_WRITE, list(range(33)))
    with pytest.raises(OSError) as info:
        bus.read_i2c_block_data(0x11, r.Reg.WHO_AM_I, 2)
    assert info.value.errno == 121


def _session(board) -> list:
    """A fixed sequence of commands; the raw levels it reads."""
    out = []
    out.append(board.read_raw(averaging=8).level_code)
    f = board.read_flipped(averaging=16)
    out += [f.set_code, f.reset_code]
    board.set_compensation(Axis.X, 1500)
    board.flip(Polarity.RESET)
    out.append(board.read_raw(averaging=3).level_code)
    board.flip(Polarity.SET)
    for _ in range(5):
        out.append(board.read_raw(averaging=1).level_code)
    out.append(board.read_temperature_c())
    return out


def test_serial_and_i2c_give_bit_identical_raw_levels() -> None:
    url = "mock://?profile=typical&seed=77&heading_deg=33"
    serial_board, _ = open_sim(url, link="serial")
    i2c_board, _ = open_sim(url, link="i2c")
    a, b = _session(serial_board), _session(i2c_board)
    assert a == b
    assert len({tuple(x) if isinstance(x, tuple) else x for x in a}) > 5  # noise is on: values differ


def test_bit_flips_never_reach_a_reading() -> None:
    url = "mock://?profile=typical&seed=5&heading_deg=120"
    clean, _ = open_sim(url, link="i2c")
    noisy, sim = open_sim(url + "&bit_flip_rate=0.001", link="i2c")
    for _ in range(200):
        assert noisy.read_flipped(averaging=4) == clean.read_flipped(averaging=4)
    link = noisy.transport.link
    assert link.bus.bits_flipped > 50 and link.integrity_errors + link.nacks > 10  # they happened, and were caught
    # and the readings are the physics: the flipped signal is the true field within noise
    reading = noisy.read_flipped(averaging=64)
    truth, sensed = oracle.true_board(sim), oracle.field_along_sensors(sim)
    for i in range(2):
        signal = (reading.set_code[i] - reading.reset_code[i]) / 2  # eq. 4
        assert signal == pytest.approx(truth.signal_codes(i, sensed[i]), abs=0.05 * 128)  # 0.05 A/m


def test_random_nacks_are_retried() -> None:
    # PROTOCOL.md R7.2-host-repeats
    board, _ = open_sim("mock://?profile=ideal&nack_rate=0.05&heading_deg=10", link="i2c")
    readings = [board.read_flipped(averaging=1) for _ in range(50)]
    assert all(r_ == readings[0] for r_ in readings)
    assert board.transport.link.nacks > 0


def test_mid_session_nack_is_a_typed_error_naming_the_address() -> None:
    board, _ = open_sim("mock://?profile=ideal&nack_at=40", link="i2c")
    with pytest.raises(I2CNackError, match="0x2C"):
        for _ in range(100):
            board.read_raw()


def test_board_answering_at_another_address() -> None:
    # PROTOCOL.md R7.1-address
    clock = ManualClock()
    bus, address = bus_for_url("mock-i2c://0x2d?board_address=0x2d", clock=clock)
    assert address == 0x2D
    from drivers import open_board
    board = open_board("mock-i2c://0x2d", clock=clock, i2c_bus=bus, i2c_address=address)
    assert board.info.serial_number.startswith("SIM-")


def run(capsys, *argv: str) -> tuple[int, str]:
    code = main(list(argv))
    return code, capsys.readouterr().err


@pytest.mark.parametrize("port, fragment", [
    ("mock-i2c://0x11", "no acknowledge from 0x11"),
    ("i2c:17:0x2c", "no I2C bus 17"),
    ("mock-i2c://?nack_at=6", "no acknowledge from 0x2C"),
])
def test_i2c_failures_give_one_line_and_a_link_exit(capsys, port: str, fragment: str) -> None:
    code, err = run(capsys, "read", "--port", port)
    assert code == EXIT_LINK
    lines = err.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0] and "Traceback" not in err


def test_i2c_only_keys_are_refused_on_serial(capsys) -> None:
    code, err = run(capsys, "info", "--port", "mock://?bit_flip_rate=0.1")
    assert code == EXIT_USAGE and "i2c link only" in err


def test_heading_over_i2c_on_an_ideal_board(capsys) -> None:
    for heading in (45.0, 135.0, 225.0, 315.0):
        code = main(["heading", "--port", f"mock-i2c://?profile=ideal&heading_deg={heading}", "--count", "2",
                     "--json"])
        out = capsys.readouterr().out
        assert code == 0
        for line in out.splitlines():
            assert abs((json.loads(line)["heading_deg"] - heading + 180) % 360 - 180) < 0.05


def test_register_level_identify_matches_serial_identify() -> None:
    serial_board, _ = open_sim("mock://?profile=worst&seed=3", link="serial")
    i2c_board, _ = open_sim("mock://?profile=worst&seed=3", link="i2c")
    assert serial_board.info == i2c_board.info
    assert np.isclose(i2c_board.read_temperature_c(), 25.0)


def _crc8_by_hand(data: bytes) -> int:
    """PROTOCOL.md §7.2: polynomial 0x07, initial 0, no reflection, bit by bit."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def test_register_transfers_laid_out_by_hand_from_protocol_md() -> None:
    """§7.2 and §7.3, at address 0x2C: a DAC_X write and read (wide: CRC-16 + PEC) and a STATUS read (PEC only)."""
    assert _crc8_by_hand(b"123456789") == 0xF4
    addr_w, addr_r = 0x2C << 1, (0x2C << 1) | 1
    data = (-1234).to_bytes(4, "little", signed=True)  # DAC_X, 0x50: i32 code
    crc = crc16_ccitt_false(bytes([0x50]) + data).to_bytes(2, "little")
    write = bytes([0x50]) + data + crc
    assert r.encode_write(0x2C, 0x50, data) == write + bytes([_crc8_by_hand(bytes([addr_w]) + write)])
    read = data + crc
    assert r.encode_read_reply(0x2C, 0x50, data) == read + bytes([_crc8_by_hand(bytes([addr_w, 0x50, addr_r]) + read)])
    status = bytes([0b0100_0100])  # STATUS, 0x20, one byte: RESET and STREAMING; no CRC-16
    assert r.encode_read_reply(0x2C, 0x20, status) == status + bytes([_crc8_by_hand(bytes([addr_w, 0x20, addr_r]) +
                                                                                    status)])
