"""Ports by what they are: `compass-bench ports` lists USB identity, and hwgrep:// finds a board by serial number
or VID:PID. pyserial's port list is replaced by ListPortInfo entries made here; the board behind them is a real
pty served by a simulator process."""

from __future__ import annotations

import json

import pytest
from serial.tools import list_ports
from serial.tools.list_ports_common import ListPortInfo

from bench.cli import main
from drivers import portlock
from drivers.ports import list_serial_ports
from tests.bench.cli.test_cli import mock_process


def _usb(device: str, vid: int, pid: int, serial: str | None, manufacturer: str, product: str,
         location: str) -> ListPortInfo:
    info = ListPortInfo(device, skip_link_detection=True)
    info.vid, info.pid, info.serial_number = vid, pid, serial
    info.manufacturer, info.product, info.location = manufacturer, product, location
    info.description = product
    info.hwid = info.usb_info()  # what list_ports_linux sets: "USB VID:PID=0403:6001 SER=... LOCATION=..."
    return info


def _fake(monkeypatch, entries: list[ListPortInfo]) -> None:
    monkeypatch.setattr(list_ports, "comports", lambda include_links=False: list(entries))


def _entries(pty: str) -> list[ListPortInfo]:
    plain = ListPortInfo("/dev/ttyS0", skip_link_detection=True)  # a UART without USB identity: n/a fields
    return [plain,
            _usb("/dev/ttyUSB7", 0x0403, 0x6001, "A9XK2Q", "FTDI", "FT232R USB UART", "1-1.3"),
            _usb(pty, 0x0403, 0x6001, "A12345", "FTDI", "FT232R USB UART", "1-1.2"),
            _usb("/dev/ttyACM0", 0x2341, 0x0043, None, "Arduino (www.arduino.cc)", "Uno", "1-1.4:1.0")]


def test_ports_lists_usb_identity_as_a_table_and_json(monkeypatch, capsys) -> None:
    _fake(monkeypatch, _entries("/dev/pts/99"))
    assert main(["ports", "--json"]) == 0
    ports = json.loads(capsys.readouterr().out)["ports"]
    assert [p["device"] for p in ports] == ["/dev/pts/99", "/dev/ttyACM0", "/dev/ttyUSB7", "/dev/ttyS0"]  # USB first
    ftdi = ports[0]
    assert (ftdi["vid"], ftdi["pid"], ftdi["vid_pid"]) == (0x0403, 0x6001, "0403:6001")
    assert (ftdi["serial_number"], ftdi["manufacturer"], ftdi["product"], ftdi["location"]) == \
        ("A12345", "FTDI", "FT232R USB UART", "1-1.2")
    assert ftdi["hwgrep"] == "hwgrep://SER=A12345"
    assert ports[1]["serial_number"] is None and ports[1]["hwgrep"] == "hwgrep://VID:PID=2341:0043"
    assert ports[3]["vid_pid"] == "" and ports[3]["hwgrep"] == "" and ports[3]["description"] == ""
    assert main(["ports"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == ["DEVICE", "VID:PID", "SERIAL", "MANUFACTURER", "PRODUCT", "LOCATION", "FIND",
                                "IT", "AGAIN", "WITH"]
    row = table[1]
    for cell in ("/dev/pts/99", "0403:6001", "A12345", "FTDI", "FT232R USB UART", "1-1.2", "hwgrep://SER=A12345"):
        assert cell in row
    assert table[-1].split() == ["/dev/ttyS0", "-", "-", "-", "-", "-", "-"]


def test_no_ports(monkeypatch, capsys) -> None:
    _fake(monkeypatch, [])
    assert main(["ports"]) == 0
    assert "no serial ports found" in capsys.readouterr().out
    assert list_serial_ports() == []


@pytest.mark.parametrize("url", ["hwgrep://SER=A12345", "hwgrep://VID:PID=0403:6001&n=2"])
def test_hwgrep_opens_the_board_by_serial_number_or_vid_pid_and_locks_the_device(monkeypatch, capsys,
                                                                                 url: str) -> None:
    with mock_process("--pty", "mock://?profile=ideal&serial_number=BOARD-42") as (pty, _control):
        entries = _entries(pty)
        if "n=2" in url:  # hwgrep sorts the matches by device: another FT232R before the pty, so it is the second
            entries[1].device = "/dev/hvc0"
        _fake(monkeypatch, entries)
        seen: list[bool] = []
        original = portlock.acquire

        def acquire(device: str) -> str:
            seen.append(device == pty)
            return original(device)
        monkeypatch.setattr(portlock, "acquire", acquire)
        assert main(["--port", url, "info", "--json"]) == 0, capsys.readouterr().err
        info = json.loads(capsys.readouterr().out)
        assert info["serial_number"] == "BOARD-42"
        assert seen == [True]  # the device hwgrep found is the one locked


def test_hwgrep_without_a_match_is_one_line(monkeypatch, capsys) -> None:
    _fake(monkeypatch, _entries("/dev/pts/99"))
    assert main(["--port", "hwgrep://SER=NOPE", "info"]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("compass-bench: error: hwgrep://SER=NOPE: no serial port matches")
    assert "compass-bench ports" in err
