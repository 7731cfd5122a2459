"""The simulated board's calibration storage (PROTOCOL.md §5): two slots in the NVM and the write in progress.

The same rules as the C firmware's storage.c: a write goes to the slot that is not active, its
header is programmed last (until it is whole, the old slot rules), the older copy is retired after
the commit, and a planned power cut (key power_cut_at_byte) counts the bytes of the next write.
Refusals raise BoardError with the code and detail of PROTOCOL.md §4.11-4.16.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_protocol import messages as m
from firmware_protocol import precompiled, storage
from firmware_protocol.crc import crc16_ccitt_false

from .errors import BoardError
from .nvm import Nvm

_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass
class _Write:
    slot: int
    length: int
    crc: int
    format: int
    written: int = 0


_DATACLASS_CODE.close()  # the last dataclass of this module is made


class CalibrationStore:
    """Calibration slots over the board's NVM, with the write in progress and a planned power cut."""

    def __init__(self, nvm: Nvm, *, max_payload: int, power_cut_at_byte: int = 0,
                 capacity: int = storage.RECORD_CAPACITY) -> None:
        self.nvm = nvm
        self.max_payload = max_payload
        self.capacity = capacity  # cal_capacity: each slot is the 16-byte header and this many bytes (§5)
        self._write: _Write | None = None
        self.mutant = ""  # a planted bug of mocks/mutants.py, set by the board
        self._power_cut_at = power_cut_at_byte
        self._cache_key = -1
        self._cache: storage.StoredRecord | None = None

    def plan_power_cut(self, at_byte: int) -> None:
        """Lose power at the ``at_byte``-th byte programmed by the next calibration write (0: never)."""
        self._power_cut_at = at_byte

    def power_up(self) -> None:
        """After a power-up or reset: no write is open, and a cut planned for an earlier write is gone."""
        self.nvm.arm_power_cut(None)  # a planned cut belongs to the calibration write it was armed for
        self._write = None

    def image(self) -> bytes:
        """The storage area as it is in the NVM."""
        return self.nvm.read(0, storage.storage_size(self.capacity))

    def active(self) -> storage.StoredRecord | None:
        """The valid record, re-parsed only when the NVM changed (the firmware keeps it in RAM too)."""
        if self._cache_key != self.nvm.changes:
            self._cache = storage.active_record(self.image(), self.capacity)
            self._cache_key = self.nvm.changes
        return self._cache

    def info(self) -> m.CalInfoReply:
        """CAL_INFO (PROTOCOL.md §4.11)."""
        record = self.active()
        if record is None:
            return m.CalInfoReply(0, 0xFF, 0, 0, 0, 0, self.capacity)
        h = record.header
        return m.CalInfoReply(1, record.slot, h.generation, h.length, h.record_crc, h.record_format, self.capacity)

    def read(self, req: m.CalRead) -> m.CalReadReply:
        """CAL_READ (§4.12): a chunk of the active record."""
        record = self.active()
        if self.mutant == "cal_read_open_write" and self._write is not None and record is not None:
            base = self._offset(self._write.slot) + storage.SLOT_HEADER_SIZE
            return m.CalReadReply(req.offset, self.nvm.read(base + req.offset, req.length))
        if record is None:
            raise BoardError(m.ErrorCode.NO_CALIBRATION)
        if req.length > m.cal_chunk_limit(self.max_payload) or req.offset + req.length > record.header.length:
            raise BoardError(m.ErrorCode.BAD_ARGUMENT, record.header.length)
        return m.CalReadReply(req.offset, record.data[req.offset:req.offset + req.length])

    def begin(self, req: m.CalWriteBegin) -> m.CalWriteBeginReply:
        """CAL_WRITE_BEGIN (§4.13): erase the inactive slot and open a write into it."""
        if not 0 < req.length <= self.capacity:
            raise BoardError(m.ErrorCode.BAD_ARGUMENT, self.capacity)
        slot = storage.target_slot(self.image(), self.capacity)
        self.nvm.erase(self._offset(slot), storage.slot_size(self.capacity))
        if self._power_cut_at:
            self.nvm.arm_power_cut(self._power_cut_at)  # counts this write's bytes, header included
            self._power_cut_at = 0
        self._write = _Write(slot, req.length, req.record_crc, req.record_format)
        return m.CalWriteBeginReply()

    def data(self, req: m.CalWriteData) -> m.CalWriteDataReply:
        """CAL_WRITE_DATA (§4.14): the next chunk, or the last one again (a retry)."""
        w = self._write
        if w is None:
            raise BoardError(m.ErrorCode.WRITE_SEQUENCE)
        if req.offset != w.written and req.offset + len(req.data) != w.written:
            raise BoardError(m.ErrorCode.WRITE_SEQUENCE, w.written)
        if req.offset + len(req.data) > w.length:
            raise BoardError(m.ErrorCode.BAD_ARGUMENT, w.length)
        base = self._offset(w.slot) + storage.SLOT_HEADER_SIZE
        if req.offset != w.written and self.nvm.read(base + req.offset, len(req.data)) != req.data:
            raise BoardError(m.ErrorCode.WRITE_SEQUENCE, w.written)  # a resend with other bytes (§4.14)
        self.nvm.write(base + req.offset, req.data)
        w.written = req.offset + len(req.data)
        return m.CalWriteDataReply(req.offset, len(req.data))

    def commit(self) -> m.CalWriteCommitReply:
        """CAL_WRITE_COMMIT (§4.15): check the CRC, program the header last, retire the older copy."""
        w = self._write
        if w is None or w.written != w.length:
            raise BoardError(m.ErrorCode.WRITE_SEQUENCE, 0 if w is None else w.written)
        base = self._offset(w.slot)
        data = self.nvm.read(base + storage.SLOT_HEADER_SIZE, w.length)
        if crc16_ccitt_false(data) != w.crc:
            self._write = None
            raise BoardError(m.ErrorCode.CRC_MISMATCH, crc16_ccitt_false(data))
        generation = 1 if self.mutant == "generation_not_counted" else \
            storage.next_generation(self.image(), self.capacity)
        if generation == storage.ERASED_GENERATION:  # §4.15: the top generation reads as erased memory
            self._write = None
            raise BoardError(m.ErrorCode.STORAGE_ERROR, 0)
        header = storage.SlotHeader(generation, w.format, w.length, w.crc)
        self._write = None
        self.nvm.write(base, header.pack())  # the header goes last: until it is whole, the old slot rules
        older = 1 - w.slot
        if storage.parse_slot(self.image(), older, self.capacity) is not None:
            # retire the older copy (program its magic to zero, no erase needed): one valid slot remains
            self.nvm.write(self._offset(older), storage.RETIRED_MAGIC_UNIT)
        self.nvm.arm_power_cut(None)  # a cut planned past this write's last byte ends with the write
        return m.CalWriteCommitReply(generation)

    def erase(self) -> m.CalEraseReply:
        """CAL_ERASE (§4.16): both headers, the older slot first, and any open write."""
        active = self.active()
        order = [0, 1] if active is None else [1 - active.slot, active.slot]  # older first
        for slot in order:
            self.nvm.erase(self._offset(slot), storage.SLOT_HEADER_SIZE)
        if self.mutant != "erase_keeps_write":
            self._write = None
        return m.CalEraseReply()

    def _offset(self, slot: int) -> int:
        return storage.slot_offset(slot, self.capacity)
