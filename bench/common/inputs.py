"""The one way compass-bench reads a file a user names (issue 29): the input rule.

* Only regular files are read. A FIFO, a device (``/dev/zero``), a socket or a folder is refused at
  once, from its ``stat``: nothing is opened on it, so nothing blocks and nothing grows without bound.
* Symbolic links are followed; a loop of them is refused by name.
* Each kind of file has a size limit (:data:`LIMITS`): a capture 256 MiB, a calibration, limits or
  station file 1 MiB. A bigger file is refused with its size and the limit.
* Text is UTF-8: a file that is not says where the first bad byte is.
* JSON is parsed with a bounded nesting depth (64) and bounded numbers (at most 40 digits): a
  file of 100 000 ``[`` or an integer of 5 000 digits is one clear line, not a traceback.

Every refusal is :class:`InputError` (exit 2) whose message starts with the label given (the option
and the path, e.g. ``--cal cal.json``).
"""

from __future__ import annotations

import enum
import errno
import json
import os
import stat
from typing import Any

EXIT_BAD_INPUT = 2
MiB = 1024 * 1024


class InputKind(enum.Enum):
    CAPTURE = "capture"
    CALIBRATION = "calibration"
    LIMITS = "limits"
    STATION = "station"


LIMITS = {InputKind.CAPTURE: 256 * MiB, InputKind.CALIBRATION: 1 * MiB, InputKind.LIMITS: 1 * MiB,
          InputKind.STATION: 1 * MiB}
MAX_JSON_DEPTH = 64
MAX_NUMBER_CHARS = 40  # a binary64 needs 17 significant digits; 40 characters leave room for sign and exponent


class InputError(ValueError):
    """A file the user named that cannot be read as the input it should be; exit 2."""

    exit_code = EXIT_BAD_INPUT


def check_input(path: str | os.PathLike[str], label: str, kind: InputKind) -> os.stat_result:
    """The stat of ``path`` when it can be read as a ``kind`` file; else InputError (nothing opened)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputError(f"{label}: no such file") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise InputError(f"{label}: a loop of symbolic links: give the file itself") from None
        raise InputError(f"{label}: cannot read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        from bench.common.output import file_kind
        raise InputError(f"{label}: is {file_kind(st.st_mode)}, not a regular file: give a {kind.value} file")
    limit = LIMITS[kind]
    if st.st_size > limit:
        raise InputError(f"{label}: {st.st_size / MiB:.1f} MiB is too big for a {kind.value} file (at most "
                         f"{limit // MiB} MiB)")
    return st


def read_input_bytes(path: str | os.PathLike[str], label: str, kind: InputKind) -> bytes:
    """The whole content of a regular file of at most the kind's size limit."""
    check_input(path, label, kind)
    limit = LIMITS[kind]
    try:
        # O_NONBLOCK: a file swapped for a FIFO after the check still cannot block the open
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise InputError(f"{label}: cannot read: {exc.strerror or exc}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise InputError(f"{label}: not a regular file: give a {kind.value} file")
        chunks: list[bytes] = []
        size = 0
        while True:
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                break
            size += len(chunk)
            if size > limit:
                raise InputError(f"{label}: too big for a {kind.value} file (at most {limit // MiB} MiB)")
            chunks.append(chunk)
    except OSError as exc:
        raise InputError(f"{label}: cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    return b"".join(chunks)


def read_input_text(path: str | os.PathLike[str], label: str, kind: InputKind) -> str:
    """A regular file's content as UTF-8 text; a byte that is not says where it is."""
    data = read_input_bytes(path, label, kind)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise InputError(f"{label}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}, line "
                         f"{line}): give a text file") from None


def _depth(text: str) -> int:
    """The deepest nesting of [ and { in JSON text (strings skipped)."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > MAX_JSON_DEPTH:
                    return deepest
        elif ch in "]}":
            depth -= 1
    return deepest


def _number(kind: type) -> Any:
    def parse(text: str) -> Any:
        if len(text) > MAX_NUMBER_CHARS:
            raise InputError(f"a number of {len(text)} characters (at most {MAX_NUMBER_CHARS}): {text[:12]}...")
        return kind(text)
    return parse


def parse_json(text: str, label: str) -> Any:
    """JSON with bounded depth and number size; InputError (naming ``label``) for anything else."""
    if _depth(text) > MAX_JSON_DEPTH:
        raise InputError(f"{label}: nested deeper than {MAX_JSON_DEPTH} levels: not a file this tool writes")
    try:
        return json.loads(text, parse_int=_number(int), parse_float=_number(float))
    except InputError as exc:
        raise InputError(f"{label}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{label}: not JSON: {exc.msg} at line {exc.lineno}") from None
    except (ValueError, RecursionError) as exc:
        raise InputError(f"{label}: not JSON: {exc}") from None


def read_json(path: str | os.PathLike[str], label: str, kind: InputKind) -> Any:
    """A JSON file by the input rule."""
    return parse_json(read_input_text(path, label, kind), label)
