"""A power cut at every byte of a calibration write leaves the old or the new record, never neither."""

from __future__ import annotations

import pytest

from drivers import CompassError
from firmware_protocol import storage
from firmware_protocol.calibration import RECORD_FORMAT, CalibrationRecord
from tests.conftest import open_sim

OLD = CalibrationRecord(model="ELLIPSE", dims=2, offset=(1.0, 2.0), matrix=((1.0, 0.0), (0.0, 1.0)),
                        field_strength=18.0, board_serial="OLD")
NEW = CalibrationRecord(model="REFERENCE_ANGLE", dims=2, offset=(-3.0, 0.5), matrix=((1.02, 0.01), (0.01, 0.98)),
                        field_strength=19.0, board_serial="NEW")


@pytest.mark.parametrize("link, stride", [("serial", 1), ("i2c", 5), pytest.param("i2c", 1, marks=pytest.mark.slow)])
def test_power_cut_at_every_byte(link: str, stride: int) -> None:
    """Every byte over serial; over I2C's paged writes every fifth byte and the last in the default run,
    every byte in the slow tier."""
    # PROTOCOL.md R5-write-order R5-slot-valid
    # every byte programmed: the record, its header, then the retirement of the older slot
    total = len(NEW.pack()) + storage.SLOT_HEADER_SIZE + len(storage.RETIRED_MAGIC_UNIT)
    outcomes = {"old": 0, "new": 0}
    for cut in sorted({*range(1, total + 1, stride), total}):
        board, sim = open_sim("mock://?profile=ideal&power_cut_at_byte=0", link=link)
        board.cal_write(OLD.pack(), RECORD_FORMAT)
        sim.cal_store.plan_power_cut(cut)
        with pytest.raises(CompassError):
            board.cal_write(NEW.pack(), RECORD_FORMAT)
        assert not sim.powered
        sim.power_cycle()
        image = sim.nvm.read(0, storage.STORAGE_SIZE)
        record = storage.active_record(image)
        assert record is not None, f"no valid calibration after a cut at byte {cut}"
        held = CalibrationRecord.unpack(record.data)
        assert held in (OLD, NEW), cut
        outcomes["old" if held == OLD else "new"] += 1
        board.identify()
        assert board.cal_read() == (RECORD_FORMAT, held.pack())  # and the board serves it after power-up
    assert outcomes["old"] > 0 and outcomes["new"] > 0


def test_power_cut_key_in_the_port_string() -> None:
    board, sim = open_sim("mock://?profile=ideal&power_cut_at_byte=5", timeout_s=0.05)
    with pytest.raises(CompassError):
        board.cal_write(NEW.pack(), RECORD_FORMAT)
    sim.power_cycle()
    assert storage.active_record(sim.nvm.read(0, storage.STORAGE_SIZE)) is None  # there was none before


def test_a_power_cut_right_after_the_commit_is_reported_keeps_the_new_record(link, monkeypatch) -> None:
    # PROTOCOL.md R6-busy-commit
    """PROTOCOL.md §6 [R6-busy-commit]: once the first non-BUSY CAL_INFO after the COMMIT reply reports the
    record, it is in non-volatile memory. The supply goes right then (before the driver's read-back)."""
    board, sim = open_sim("mock://?profile=ideal", link=link)
    board.cal_write(OLD.pack(), RECORD_FORMAT)
    reported = []
    committed = board._cal_committed

    def then_cut(*args: int) -> None:
        committed(*args)  # the board has just reported the record committed
        reported.append(args[0])
        sim.power_off()

    monkeypatch.setattr(board, "_cal_committed", then_cut)
    with pytest.raises(CompassError):
        board.cal_write(NEW.pack(), RECORD_FORMAT)  # its read-back meets a board without power
    assert reported, "the board never reported the commit"
    sim.power_on()
    record = storage.active_record(sim.nvm.read(0, storage.STORAGE_SIZE))
    assert record is not None and CalibrationRecord.unpack(record.data) == NEW
    assert record.header.generation == reported[0]
