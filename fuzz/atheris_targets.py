"""Coverage-guided fuzzing of the parsers with atheris, for runs longer than the test suite's.

    pip install atheris
    python fuzz/atheris_targets.py TARGET [atheris/libFuzzer options, e.g. -max_total_time=600]

TARGET: frames, batch, registers, csv, calibration. Anything but the project's own errors
is a finding.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _frames(data: bytes) -> None:
    from firmware_protocol import messages as m
    from firmware_protocol.framing import Frame, FrameDecoder
    for item in FrameDecoder().feed(data):
        if isinstance(item, Frame):
            try:
                m.decode_message(item)
            except m.MessageError:
                pass


def _batch(data: bytes) -> None:
    from firmware_protocol.batch import decode_stream_buffer
    decode_stream_buffer(data)


def _registers(data: bytes) -> None:
    from firmware_protocol import registers as r
    if len(data) < 3:
        return
    try:
        r.decode_write(data[0] & 0x7F, data[2:])
    except r.IntegrityError:
        pass
    try:
        r.decode_read_reply(data[0] & 0x7F, data[1], data[2:], len(data) % 30)
    except r.IntegrityError:
        pass


def _csv(data: bytes) -> None:
    from bench.procedures.capture import CaptureFileError, parse_csv
    try:
        parse_csv(data.decode("utf-8", "replace"))
    except CaptureFileError:
        pass


def _calibration(data: bytes) -> None:
    import json

    from firmware_protocol.calibration import CalibrationRecord, CalibrationRecordError
    try:
        CalibrationRecord.unpack(data)
    except CalibrationRecordError:
        pass
    try:
        CalibrationRecord.from_json_dict(json.loads(data.decode("utf-8", "replace")))
    except (CalibrationRecordError, ValueError):
        pass


TARGETS = {"frames": _frames, "batch": _batch, "registers": _registers, "csv": _csv, "calibration": _calibration}


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in TARGETS:
        sys.exit(f"usage: {sys.argv[0]} {{{','.join(TARGETS)}}} [libFuzzer options]")
    import atheris
    target = TARGETS[sys.argv[1]]
    atheris.Setup([sys.argv[0]] + sys.argv[2:], target)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
