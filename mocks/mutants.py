"""Planted bugs for mutation testing of the conformance checker (issue 30): the simulator key ``mutant=NAME``.

Each mutant is a bug of the kind real firmware has, breaking one rule of PROTOCOL.md (its id), and is
switched on only by the key: a board without it runs none of this. tests/bench/test_mutants.py runs
``compass-bench conformance``'s checks against each and fails unless every one is caught (the C
firmware's counterparts are compiled in with EXTRA_CFLAGS=-DKMZ_MUTANT_<NAME>). ``query`` is the rest of
the simulator's URL a mutant needs to show (a small max_payload, no temperature sensor); ``link`` where
it lives.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Mutant:
    name: str
    rule: str  # the PROTOCOL.md rule id it breaks
    bug: str
    query: str = "profile=typical"
    link: str = "serial"


MUTANTS: dict[str, Mutant] = {m.name: m for m in (
    Mutant("frame_over_max_payload", "R2.4-max-payload",
           "stream frames filled to 1024 bytes' worth of samples whatever max_payload the board announced",
           "profile=typical&max_payload=256"),
    Mutant("block_tail_taken", "R2.4-oversize-block",
           "the receive buffer wraps: the bytes after an over-long block's limit start a frame of their own"),
    Mutant("long_request_cut_short", "R2.4-long-request",
           "a request longer than max_payload is cut to max_payload bytes and executed",
           "profile=typical&max_payload=256"),
    Mutant("retry_executed_again", "R3.3-cache", "no reply cache: a retry (same seq and payload) runs again"),
    Mutant("stream_temperature_zero", "R4.9-no-sensor-temperature",
           "stream samples of a board without a temperature sensor carry 0, not -32768",
           "profile=typical&temperature_sensor=false"),
    Mutant("cal_read_open_write", "R4.12-during-write",
           "CAL_READ and CAL_INFO during an open write read the slot being written"),
    Mutant("read_raw_averaging_first", "R4.5-errors",
           "READ_RAW checks the averaging before the axes mask (error order)"),
    Mutant("dac_code_unchecked", "R4.4-errors", "SET_COMPENSATION takes a DAC code outside the DAC's range"),
    Mutant("sample_skipped_uncounted", "R4.9-frames",
           "every 50th stream sample is lost (its counter skipped, the frame begun sent) and not counted in "
           "dropped_total"),
    Mutant("flip_stream_ends_set", "R4.9-flip-polarity",
           "a FLIP stream puts the polarity back to SET when it stops (state change)"),
    Mutant("reset_flag_not_set", "R3.5-reset-flag", "after power-up and RESET the frames do not carry the RESET flag"),
    Mutant("reply_in_highest_version", "R3.4-reply-version",
           "replies are written in the board's highest version, not the request's"),
    Mutant("period_zero_echoed", "R4.9-period-used", "STREAM_START with period 0 answers period_us 0"),
    Mutant("unknown_type_dropped", "R2.5-unknown-type", "a frame of type 0x40 or above is dropped, not answered"),
    Mutant("generation_not_counted", "R4.15-commit", "COMMIT writes generation 1 every time"),
    Mutant("erase_keeps_write", "R4.15-write-ends", "CAL_ERASE leaves an open write open"),
    Mutant("answer_late", "R6-answer-time",
           "every reply waits 50 ms for a housekeeping task (a blocking debug print, a slow EEPROM poll) before it "
           "goes out: PING and GET_STATE answer after 50 ms, §6 allows 20 ms plus the work"),
    Mutant("fifo_stop_keeps_streaming", "R7.4-fifo-stop", "I2C CONTROL FIFO_STOP does not stop the stream",
           link="i2c"),
)}


def check(name: str) -> str:
    """The mutant's name, or ValueError naming the known ones ('' is no mutant)."""
    if name and name not in MUTANTS:
        raise ValueError(f"mutant {name!r} is not one of {', '.join(MUTANTS)}")
    return name
