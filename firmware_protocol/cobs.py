"""Consistent Overhead Byte Stuffing (Cheshire and Baker, 1999).

It removes every 0x00 from a frame so that 0x00 can delimit frames on the line (PROTOCOL.md §2.1).
"""

from __future__ import annotations


class CobsDecodeError(ValueError):
    """The bytes between two delimiters are not a valid COBS encoding."""


def cobs_encode(data: bytes | bytearray | memoryview) -> bytes:
    """Encode ``data``; the result holds no 0x00 and is at most len + ceil(len/254) + 1 bytes.

    The trailing 0x00 delimiter is *not* appended: framing adds it.
    """
    data = bytes(data)
    out = bytearray()
    code_index = 0
    out.append(0)  # placeholder for the first code byte
    code = 1
    last = len(data) - 1
    for position, byte in enumerate(data):
        if byte == 0:
            out[code_index] = code
            code_index = len(out)
            out.append(0)
            code = 1
            continue
        out.append(byte)
        code += 1
        if code == 0xFF and position != last:
            # a full 254-byte run; a new block starts only if data follows
            out[code_index] = code
            code_index = len(out)
            out.append(0)
            code = 1
    if code_index < len(out):
        out[code_index] = code
    return bytes(out)


def cobs_decode(data: bytes | bytearray | memoryview) -> bytes:
    """Decode one COBS block (without its delimiter); raises CobsDecodeError if malformed."""
    data = bytes(data)
    out = bytearray()
    index = 0
    length = len(data)
    if length == 0:
        raise CobsDecodeError("empty COBS block")
    while index < length:
        code = data[index]
        if code == 0:
            raise CobsDecodeError(f"zero byte inside COBS block at offset {index}")
        end = index + code
        if end > length:
            raise CobsDecodeError(
                f"COBS code {code} at offset {index} runs past the end of the block ({length} bytes)"
            )
        chunk = data[index + 1 : end]
        if 0 in chunk:
            raise CobsDecodeError(f"zero byte inside COBS block after offset {index}")
        out += chunk
        index = end
        if code != 0xFF and index < length:
            out.append(0)
    return bytes(out)


def cobs_max_encoded_length(length: int) -> int:
    """Worst-case encoded size of ``length`` bytes, delimiter not included."""
    return length + (length // 254) + 1
