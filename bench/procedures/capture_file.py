"""Capture files: the rows a calibration is fitted from, read as real files come and written as ``capture`` does.

A file is optional ``# key: value`` metadata lines (``unit``, ``source``, ``board_serial``,
``measurement_mode``, ``temperature_c``...; other ``#`` lines are comments), optional preamble
lines a logger wrote before its header (``Fs,50.00``: skipped and reported), a header row, then one
reading per row. Separators: comma, tab, semicolon or whitespace, the one under which the header names
the columns (``csv.Sniffer`` decides where more than one would). A UTF-8 byte-order mark is ignored.

Columns, by name (case-insensitive; ``--columns`` names them for anything else):

- the field: x, y (required), z, or the names loggers use: ``mx``, ``mag_x``, ``magX``, ``bx``,
  ``hx``, ``field_x``, ``x_field_a_per_m`` (a ``stream`` CSV) and the like; a unit suffix
  (``mx_uT``, ``mag_x (G)``: nT, uT, mT, T, G or gauss, mG, Oe, A_per_m or A/m, kA_per_m, counts, raw,
  lsb) states the field unit;
- an accelerometer: ``ax``, ``acc_x``, ``accX``, ``accel_x``... (any unit: only its direction is
  used), in the board frame (x forward, y right, z down: level and at rest it reads (0, 0, -1) g;
  ``--accel-frame`` maps another);
- pitch_deg, roll_deg (the attitude, from the board's accelerometer), heading_deg (the known angle),
  weight (the row's relative weight), flagged (1: saturated or upset, kept out of fits), time
  (``t``/``time``/``time_s``/``timestamp`` in seconds, ``time_ms``/``millis`` in ms, ``time_us``);
- a feedback capture's current_x_ma, current_y_ma (current_z_ma) and temperature_c.

Other columns are ignored and said so. The field unit is the ``# unit:`` line, a column suffix or
the command's ``--unit``; two of them that disagree are refused, as is a ``# unit:`` line given twice
with different units.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_protocol import precompiled

FEEDBACK_COLUMNS = ("current_x_ma", "current_y_ma", "current_z_ma", "temperature_c")
KNOWN_COLUMNS = ("x", "y", "z", "pitch_deg", "roll_deg", "heading_deg", "weight", "flagged") + FEEDBACK_COLUMNS
ACCEL_COLUMNS = ("ax", "ay", "az")
MAX_CSV_ROWS = 2_000_000
MAX_PREAMBLE_LINES = 20  # lines before the header a logger may write (a sample rate, a start time...)

# the board frame: x forward, y right, z down; level and at rest the accelerometer reads (0, 0, -1) g
ACCEL_FRAME_TEXT = "x forward, y right, z down: level and at rest it reads (0, 0, -1) g"


class CaptureFileError(ValueError):
    """A capture file that cannot be read as one: names the line and column."""


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass
class Capture:
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    z: list[float] | None = None
    pitch_deg: list[float] | None = None
    roll_deg: list[float] | None = None
    heading_deg: list[float] | None = None
    flagged: list[bool] = field(default_factory=list)
    ignored_columns: tuple[str, ...] = ()
    metadata: dict[str, str] = field(default_factory=dict)  # the file's "# key: value" lines
    lines: list[int] = field(default_factory=list)  # the file line of each reading (when read from a file)
    current_x_ma: list[float] | None = None
    current_y_ma: list[float] | None = None
    current_z_ma: list[float] | None = None
    temperature_c: list[float] | None = None
    weight: list[float] | None = None  # per row, relative (None: all alike)
    ax: list[float] | None = None  # an accelerometer's columns, in the board frame (any unit)
    ay: list[float] | None = None
    az: list[float] | None = None
    time_s: list[float] | None = None  # each row's time, from a time column (seconds)
    preamble: tuple[tuple[int, str], ...] = ()  # (line, text) of lines before the header, skipped
    delimiter: str = ","
    field_columns: tuple[str, ...] = ()  # the file's names of the field's x, y (z) columns
    accel_columns: tuple[str, ...] = ()  # the file's names of the accelerometer's columns
    stated_unit: str | None = None  # the unit the file states ('# unit:' or a column suffix)
    unit_source: str = ""  # where it says so

    @property
    def mode(self) -> str:
        """'feedback' or 'open_loop': as the file states (``# measurement_mode:``), else 'feedback' when
        the rows carry the coil currents that measured them."""
        stated = self.metadata.get("measurement_mode")
        if stated in ("feedback", "open_loop"):
            return stated
        return "feedback" if self.current_x_ma is not None else "open_loop"

    @property
    def unit(self) -> str | None:
        """The field unit the capture states (``# unit:`` or a column suffix), or None."""
        return self.stated_unit or self.metadata.get("unit") or None

    def __len__(self) -> int:
        return len(self.x)

    @property
    def dims(self) -> int:
        return 3 if self.z is not None else 2

    def field_array(self) -> np.ndarray:
        cols = [self.x, self.y] + ([self.z] if self.z is not None else [])
        return np.column_stack([np.asarray(c, dtype=float) for c in cols]) if len(self) else np.zeros((0, self.dims))

    def accel_array(self) -> np.ndarray | None:
        """The accelerometer's rows (n, 3) in the board frame, or None without accelerometer columns."""
        if self.ax is None or self.ay is None or self.az is None:
            return None
        return np.column_stack([np.asarray(c, dtype=float) for c in (self.ax, self.ay, self.az)])

    def columns(self) -> list[str]:
        out = ["x", "y"]
        for name in ("z", "pitch_deg", "roll_deg", "heading_deg", "weight") + FEEDBACK_COLUMNS + ACCEL_COLUMNS:
            if getattr(self, name) is not None:
                out.append(name)
        return out + ["flagged"]

    def append(self, b: Sequence[float], *, heading: float | None = None, pitch: float | None = None,
               roll: float | None = None, flagged: bool = False, current_ma: Sequence[float] | None = None,
               temperature_c: float | None = None) -> None:
        self.x.append(float(b[0]))
        self.y.append(float(b[1]))
        if len(b) > 2:
            if self.z is None:
                self.z = []
            self.z.append(float(b[2]))
        currents = list(current_ma) if current_ma is not None else []
        extra = [(f"current_{a}_ma", currents[i] if i < len(currents) else None) for i, a in enumerate("xyz")]
        for name, value in [("heading_deg", heading), ("pitch_deg", pitch), ("roll_deg", roll),
                            ("temperature_c", temperature_c), *extra]:
            if value is not None:
                if getattr(self, name) is None:
                    setattr(self, name, [])
                getattr(self, name).append(float(value))
        self.flagged.append(bool(flagged))

    # --- CSV -------------------------------------------------------------------------------------
    def to_csv_text(self) -> str:
        out = io.StringIO()
        for key, value in self.metadata.items():
            out.write(f"# {key}: {value}\n")
        writer = csv.writer(out, lineterminator="\n")
        names = self.columns()
        writer.writerow(names)
        for i in range(len(self)):
            row: list[int | str] = []
            for name in names:
                if name == "flagged":
                    row.append(int(self.flagged[i]))
                else:
                    row.append(repr(float(getattr(self, name)[i])))
            writer.writerow(row)
        return out.getvalue()

    def write_csv(self, path: str | os.PathLike[str]) -> None:
        """Atomically: a killed capture leaves the old file or the whole new one, never half."""
        from bench.common.output import write_atomic
        write_atomic(Path(path), self.to_csv_text())


def write_atomic(path: Path, text: str) -> None:
    """Kept for callers of the old name: the one output writer is bench.common.output.write_atomic."""
    from bench.common.output import write_atomic as _write
    _write(path, text)


@dataclass(frozen=True)
class ReadOptions:
    """How to read a file beyond what its own lines say (the fit and apply commands' options)."""

    columns: tuple[str, ...] = ()  # --columns: the file's names of x, y[, z[, ax, ay, az]]
    accel_frame: tuple[tuple[int, float], ...] | None = None  # --accel-frame: (file column, sign) per board axis


def read_csv(path: str | os.PathLike[str], options: ReadOptions | None = None) -> Capture:
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            return parse_csv(handle.read(), str(path), options)
    except FileNotFoundError:
        raise CaptureFileError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise CaptureFileError(f"{path}: not a text (UTF-8) CSV file") from None
    except IsADirectoryError:
        raise CaptureFileError(f"{path}: is a directory, not a CSV file") from None


def parse_accel_frame(text: str) -> tuple[tuple[int, float], ...]:
    """``x,-y,-z``: the board's x, y, z as the file's accelerometer axes (each once, a sign each)."""
    parts = [p.strip().lower() for p in text.split(",")]
    out: list[tuple[int, float]] = []
    for p in parts:
        sign = -1.0 if p.startswith("-") else 1.0
        name = p.lstrip("+-")
        if name not in ("x", "y", "z"):
            out = []
            break
        out.append(("xyz".index(name), sign))
    if len(out) != 3 or len({k for k, _ in out}) != 3:
        raise ValueError(f"--accel-frame {text!r}: give the board's x, y, z as the file's accelerometer axes, each "
                         f"once with an optional sign, such as x,-y,-z (the board frame: {ACCEL_FRAME_TEXT})")
    return tuple(out)


def _metadata_line(line: str) -> tuple[str, str] | None:
    body = line.lstrip()[1:].strip()
    key, sep, value = body.partition(":")
    key = key.strip().lower()
    if not sep or not key or " " in key:
        return None  # a comment
    return key, value.strip()


# --- column names -------------------------------------------------------------------------------

# a field column's unit suffix (lower case) -> the unit's name
_SUFFIX_UNITS = {"ut": "uT", "µt": "uT", "μt": "uT", "nt": "nT", "mt": "mT", "t": "T", "tesla": "T", "g": "G",
                 "gauss": "G", "mg": "mG", "oe": "Oe", "a/m": "A/m", "a_per_m": "A/m", "apm": "A/m", "ka/m": "kA/m",
                 "ka_per_m": "kA/m", "counts": "counts", "count": "counts", "lsb": "counts", "raw": "counts",
                 "codes": "codes"}
_ACCEL_SUFFIXES = ("g", "mg", "m/s2", "m/s^2", "ms2", "mps2", "raw", "counts", "lsb")
_PAREN_UNIT = re.compile(r"^(?P<base>.+?)\s*[(\[]\s*(?P<unit>[^)\]]+?)\s*[)\]]$")  # mx (uT), mag_x [nT]
_TIME_SCALE = {"t": 1.0, "time": 1.0, "time_s": 1.0, "t_s": 1.0, "timestamp": 1.0, "timestamp_s": 1.0,
               "seconds": 1.0, "elapsed_s": 1.0, "time_ms": 1e-3, "t_ms": 1e-3, "timestamp_ms": 1e-3, "millis": 1e-3,
               "ms": 1e-3, "time_us": 1e-6, "t_us": 1e-6, "timestamp_us": 1e-6, "micros": 1e-6}


def _field_aliases(axis: str) -> set[str]:
    a = axis
    return {a, f"m{a}", f"m_{a}", f"mag{a}", f"mag_{a}", f"magn_{a}", f"mag.{a}", f"b{a}", f"b_{a}", f"h{a}",
            f"h_{a}", f"field_{a}", f"{a}_field", f"magnetometer_{a}", f"magnetometer{a}", f"compass_{a}",
            f"{a}_mag", f"mag{a}_raw", f"m{a}_raw", f"{a}_field_a_per_m"}


def _accel_aliases(axis: str) -> set[str]:
    a = axis
    return {f"a{a}", f"a_{a}", f"acc{a}", f"acc_{a}", f"accel{a}", f"accel_{a}", f"accelerometer_{a}",
            f"accelerometer{a}", f"acc.{a}", f"{a}_acc", f"{a}_accel"}


_FIELD_ALIAS = {name: axis for axis in "xyz" for name in _field_aliases(axis)}
_ACCEL_ALIAS = {name: f"a{axis}" for axis in "xyz" for name in _accel_aliases(axis)}


def _clean(name: str) -> str:
    return name.strip().strip('"').strip("'").strip()


def _role(name: str) -> tuple[str | None, str | None]:
    """(role, unit) of one header name: role x/y/z (field), ax/ay/az, a known column, 'time:<scale>', or None."""
    n = _clean(name).lower()
    if n in KNOWN_COLUMNS:
        return n, None
    if n in _TIME_SCALE:
        return f"time:{_TIME_SCALE[n]}", None
    if n in _FIELD_ALIAS:
        return _FIELD_ALIAS[n], "A/m" if n.endswith("_field_a_per_m") else None
    if n in _ACCEL_ALIAS:
        return _ACCEL_ALIAS[n], None
    for base, suffix in _splits(n):
        if base in _FIELD_ALIAS and suffix in _SUFFIX_UNITS:
            return _FIELD_ALIAS[base], _SUFFIX_UNITS[suffix]
        if base in _ACCEL_ALIAS and suffix in _ACCEL_SUFFIXES:
            return _ACCEL_ALIAS[base], None
    return None, None


def _splits(n: str) -> list[tuple[str, str]]:
    """(name, unit) readings of a lower-case column name: 'mx (ut)', or at each '_' ('mag_x_ut', 'mx_a_per_m')."""
    m = _PAREN_UNIT.match(n)
    if m:
        return [(m.group("base").strip(), m.group("unit").strip())]
    return [(n[:i], n[i + 1:]) for i, ch in enumerate(n) if ch == "_" and 0 < i < len(n) - 1]


def _unknown_unit_suffix(names: list[str]) -> str:
    """' (mx_furlong: ...)' for the first column that names a field axis with a unit suffix this reader does not
    know, else ''."""
    for name in names:
        for base, suffix in _splits(_clean(name).lower()):
            if base in _FIELD_ALIAS and suffix not in _SUFFIX_UNITS:
                return (f"; {_clean(name)} names the field's {_FIELD_ALIAS[base]} with the unit {suffix!r}, which "
                        f"this tool does not read: use one of uT, nT, mT, T, G, mG, Oe, A_per_m, kA_per_m, counts, "
                        f"or --columns and --unit")
    return ""


@dataclass
class _Header:
    index: dict[str, int]  # role -> column
    names: list[str]  # as the file spells them
    units: dict[str, str]  # field role -> the unit its suffix states
    time_scale: float | None = None


def _roles(names: list[str], options: ReadOptions) -> _Header:
    index: dict[str, int] = {}
    units: dict[str, str] = {}
    time_scale = None
    lower = [_clean(n).lower() for n in names]
    given = {c.strip().lower(): role for c, role in zip(options.columns, ("x", "y", "z", "ax", "ay", "az"))}
    for i, n in enumerate(lower):
        unit = None
        if options.columns:
            role = given.get(n)
            if role is None:
                role, unit = _role(n)
                if role in ("x", "y", "z", "ax", "ay", "az"):
                    role = None  # --columns names the field and accelerometer columns: no guessing beside them
        else:
            role, unit = _role(n)
        if role is None:
            continue
        if role.startswith("time:"):
            time_scale = float(role[5:])
            role = "time"
        if role in index:
            raise CaptureFileError(f"columns {names[index[role]].strip()!r} and {names[i].strip()!r} are both the "
                                   f"{_describe(role)}: name the ones to use with --columns")
        index[role] = i
        if unit is not None:
            units[role] = unit
    return _Header(index, [n.strip() for n in names], units, time_scale)


def _describe(role: str) -> str:
    if role in ("x", "y", "z"):
        return f"field's {role}"
    if role in ACCEL_COLUMNS:
        return f"accelerometer's {role[1]}"
    return f"{role} column"


def _check_header(h: _Header, name: str, line_no: int, options: ReadOptions) -> None:
    where = f"{name}: line {line_no}"
    if options.columns:
        missing = [c for c in options.columns if c.strip().lower() not in [n.lower() for n in h.names]]
        if missing:
            raise CaptureFileError(f"{where}: --columns names {missing[0]!r}, which the header does not have "
                                   f"(it has {','.join(h.names)})")
    if "x" not in h.index or "y" not in h.index:
        raise CaptureFileError(f"{where}: the header needs columns x and y, or names such as mx,my,mz or mag_x "
                               f"(found {','.join(h.names) or 'none'}; --columns X,Y[,Z[,AX,AY,AZ]] names others)"
                               + _unknown_unit_suffix(h.names))
    if ("pitch_deg" in h.index) != ("roll_deg" in h.index):
        raise CaptureFileError(f"{where}: pitch_deg and roll_deg come together")
    if ("current_x_ma" in h.index) != ("current_y_ma" in h.index):
        raise CaptureFileError(f"{where}: current_x_ma and current_y_ma come together")
    accel = [r for r in ACCEL_COLUMNS if r in h.index]
    if accel and len(accel) != 3:
        raise CaptureFileError(f"{where}: an accelerometer needs all three columns (found "
                               f"{','.join(h.names[h.index[r]] for r in accel)})")
    if accel and "z" not in h.index:
        raise CaptureFileError(f"{where}: accelerometer columns without the field's z: the gravity-aligned model "
                               f"needs a three-axis field")
    if len(set(h.units.values())) > 1:
        raise CaptureFileError(f"{where}: the field columns state different units ("
                               + ", ".join(f"{h.names[h.index[r]]}: {u}" for r, u in sorted(h.units.items()))
                               + "): one file has one field unit")


# --- separators, preamble, header -----------------------------------------------------------------

_DELIMITERS = (",", "\t", ";")


def _split(line: str, delimiter: str) -> list[str]:
    if delimiter == " ":
        return line.split()
    return next(csv.reader([line], delimiter=delimiter))


def _sniffed(sample: list[str]) -> str | None:
    """csv.Sniffer's separator for the sample, or None."""
    try:
        return csv.Sniffer().sniff("\n".join(sample), delimiters=",\t; ").delimiter
    except csv.Error:
        return None


def _header_at(line: str, sample: list[str], options: ReadOptions) -> tuple[str, _Header] | None:
    """(separator, header) when ``line`` names the field's columns under some separator; where several would,
    csv.Sniffer's pick over the line and the rows after it decides (its regular expressions cost a fresh
    process 30-100 ms, so it is asked only then)."""
    found: dict[str, _Header] = {}
    for delimiter in (*_DELIMITERS, " "):
        cells = _split(line, delimiter)
        if len(cells) < 2:
            continue
        h = _roles(cells, options)
        if "x" in h.index and "y" in h.index:
            found[delimiter] = h
    if not found:
        return None
    if len(found) > 1:
        sniffed = _sniffed(sample)
        if sniffed in found:
            return sniffed, found[sniffed]
    delimiter = next(iter(found))
    return delimiter, found[delimiter]


def _find_header(body: list[tuple[int, str]], name: str, options: ReadOptions) -> tuple[int, str, _Header]:
    """(position in ``body`` of the header, separator, header): the first of the first lines that names columns."""
    first = body[:MAX_PREAMBLE_LINES + 1]
    for pos, (_, line) in enumerate(first):
        got = _header_at(line, [line] + [t for _, t in body[pos + 1:pos + 6]], options)
        if got is not None:
            return pos, got[0], got[1]
    line_no, line = body[0]
    h = _roles(_split(line, _sniffed([line]) or ","), options)
    _check_header(h, name, line_no, options)
    raise CaptureFileError(f"{name}: line {line_no}: no header row")  # not reached: the check names what is missing


def _numbers(rows: list[str], delimiter: str, h: _Header) -> np.ndarray | None:
    """The rows as one float table (numpy's C reader; the columns in use, NaN in the rest), or None when a cell
    in use is not a plain number (then the row-by-row reader names it)."""
    use = sorted(h.index.values())
    table = np.full((len(rows), len(h.names)), np.nan)
    if delimiter != "," and rows and "," in rows[0] and "." not in rows[0]:
        rows = [r.replace(",", ".") for r in rows]  # a decimal comma (semicolon- or tab-separated files)
    try:
        if delimiter == " ":
            loaded = np.loadtxt(rows, ndmin=2, dtype=float, comments=None, usecols=use)
        else:
            loaded = np.loadtxt(rows, delimiter=delimiter, ndmin=2, dtype=float, comments=None, quotechar='"',
                                usecols=use)
    except ValueError:
        return None
    table[:, use] = loaded
    return table


def _bad_cell(rows: list[str], lines: list[int], h: _Header, delimiter: str, name: str) -> CaptureFileError:
    """The first row that is not all numbers, named (line and column)."""
    for row, line_no in zip(rows, lines, strict=True):
        cells = _split(row, delimiter)
        if len(cells) != len(h.names):
            return CaptureFileError(f"{name}: line {line_no}: {len(cells)} fields, the header has {len(h.names)}")
        for role, col in h.index.items():
            cell = cells[col].strip().strip('"')
            if role == "flagged":
                if cell not in ("0", "1", ""):
                    return CaptureFileError(f"{name}: line {line_no}: flagged={cell!r} must be 0 or 1")
                continue
            try:
                value = float(cell)
            except ValueError:
                return CaptureFileError(f"{name}: line {line_no}: {h.names[col]}={cell!r} is not a number")
            if not math.isfinite(value):
                return CaptureFileError(f"{name}: line {line_no}: {h.names[col]}={cell!r} is not finite")
    return CaptureFileError(f"{name}: unreadable readings")


def _stated_unit(h: _Header, metadata_units: list[tuple[int, str]], name: str) -> tuple[str | None, str]:
    """The one field unit the file states (its '# unit:' lines and column suffixes agree), and where."""
    stated: list[tuple[str, str]] = [(u, f"'# unit: {u}' on line {line}") for line, u in metadata_units]
    stated += [(u, f"column {h.names[h.index[role]]}") for role, u in sorted(h.units.items())]
    units = {_unit_name(u) for u, _ in stated}
    if len(units) > 1:
        a, b = stated[0], next(s for s in stated if _unit_name(s[0]) != _unit_name(stated[0][0]))
        raise CaptureFileError(f"{name}: the file states two field units, {a[0]} ({a[1]}) and {b[0]} ({b[1]}): "
                               f"correct the file to the one its readings are in")
    return (stated[0][0], stated[0][1]) if stated else (None, "")


def _unit_name(unit: str) -> str:
    return _SUFFIX_UNITS.get(unit.strip().lower(), unit.strip())


_HEAD_LINES = MAX_PREAMBLE_LINES + 7  # lines read one by one before the header is found: preamble, header, a sample


def _classify(lines: list[str], start: int, stop: int, metadata: dict[str, str],
              metadata_units: list[tuple[int, str]], body: list[tuple[int, str]], head: bool) -> None:
    """Lines ``start``..``stop``: '# key: value' metadata (before the header's sample ends), comments and blank
    lines dropped, the rest into ``body`` as (line number, text)."""
    for k in range(start, stop):
        line = lines[k]
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            item = _metadata_line(stripped) if head else None
            if item is not None:
                metadata[item[0]] = item[1]
                if item[0] == "unit":
                    metadata_units.append((k + 1, item[1]))
            continue
        body.append((k + 1, line))


_BLANK_LINE = re.compile(r"\n[ \t\r\f\v]*(\n|$)")


def parse_csv(text: str, name: str = "capture", options: ReadOptions | None = None) -> Capture:
    """A capture from CSV text; every error names the line (and the column) that is wrong."""
    options = options or ReadOptions()
    text = text.removeprefix("\ufeff")
    lines_all = text.splitlines()
    metadata: dict[str, str] = {}
    metadata_units: list[tuple[int, str]] = []
    body: list[tuple[int, str]] = []  # (line number, text) of every line that is not a comment or blank
    k = 0
    while k < len(lines_all) and len(body) < _HEAD_LINES:
        _classify(lines_all, k, k + 1, metadata, metadata_units, body, True)
        k += 1
    if not body:
        raise CaptureFileError(f"{name}: empty file; expected a header row such as 'x,y' or 'x,y,z'"
                               + (" after the # lines" if metadata else ""))
    pos, delimiter, h = _find_header(body, name, options)
    _check_header(h, name, body[pos][0], options)
    header_line = body[pos][0]
    if len(lines_all) - header_line > MAX_CSV_ROWS + 1:
        raise CaptureFileError(f"{name}: more than {MAX_CSV_ROWS} rows")
    table, rows, lines = _rows_fast(lines_all, header_line, delimiter, h)
    if table is None:
        _classify(lines_all, k, len(lines_all), metadata, metadata_units, body, False)
        rows = [t for _, t in body[pos + 1:]]
        lines = [n for n, _ in body[pos + 1:]]
        if not rows:
            raise CaptureFileError(f"{name}: a header but no readings")
        if len(rows) > MAX_CSV_ROWS:
            raise CaptureFileError(f"{name}: more than {MAX_CSV_ROWS} rows")
        table = _numbers(rows, delimiter, h)
        if table is None:
            table = _table_slowly(rows, lines, h, delimiter, name)
    _check_table(table, rows, lines, h, delimiter, name)
    unit, source = _stated_unit(h, metadata_units, name)
    capture = Capture(ignored_columns=tuple(n for i, n in enumerate(h.names) if i not in h.index.values()),
                      metadata=metadata, preamble=tuple(body[:pos]), delimiter=delimiter,
                      stated_unit=None if unit is None else _unit_name(unit), unit_source=source)
    _fill(capture, table, lines, h, options)
    return capture


def _rows_fast(lines_all: list[str], header_line: int, delimiter: str,
               h: _Header) -> tuple[np.ndarray | None, list[str], list[int]]:
    """Every row after the header in one numpy read, when they are all rows: no comment, no blank line (their
    line numbers then follow the header's). (None, [], []) otherwise: the line-by-line reader takes over."""
    rows = lines_all[header_line:]
    rest = "\n".join(rows)
    if not rows or "#" in rest or _BLANK_LINE.search("\n" + rest) or not rows[-1].strip():
        return None, [], []
    table = _numbers(rows, delimiter, h)
    if table is None:
        return None, [], []
    return table, rows, list(range(header_line + 1, header_line + 1 + len(rows)))


def _table_slowly(rows: list[str], lines: list[int], h: _Header, delimiter: str, name: str) -> np.ndarray:
    """Row by row: the first row that is not numbers where they are needed is named (line and column)."""
    table = np.full((len(rows), len(h.names)), np.nan)
    decimal_comma = delimiter != "," and bool(rows) and "," in rows[0] and "." not in rows[0]
    flag_col = h.index.get("flagged")
    for k, (row, line_no) in enumerate(zip(rows, lines, strict=True)):
        cells = _split(row.replace(",", ".") if decimal_comma else row, delimiter)
        if len(cells) != len(h.names):
            raise CaptureFileError(f"{name}: line {line_no}: {len(cells)} fields, the header has {len(h.names)}")
        for col in h.index.values():
            cell = cells[col].strip().strip('"')
            if col == flag_col and not cell:
                cell = "0"
            try:
                table[k, col] = float(cell)
            except ValueError:
                raise _bad_cell([row], [line_no], h, delimiter, name) from None
    return table


def _check_table(table: np.ndarray, rows: list[str], lines: list[int], h: _Header, delimiter: str,
                 name: str) -> None:
    """Every value in use finite, every flag 0 or 1; else the first row that is not, named."""
    values = [c for r, c in h.index.items() if r != "flagged"]
    bad = ~np.isfinite(table[:, values]).all(axis=1)
    if "flagged" in h.index:
        bad |= ~np.isin(table[:, h.index["flagged"]], (0.0, 1.0))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise _bad_cell([rows[k]], [lines[k]], h, delimiter, name)


def _fill(capture: Capture, table: np.ndarray, lines: list[int], h: _Header, options: ReadOptions) -> None:
    for role, col in h.index.items():
        values = table[:, col].tolist()
        if role in ("x", "y"):
            setattr(capture, role, values)
        elif role == "flagged":
            capture.flagged = [v == 1.0 for v in values]
        elif role == "time":
            capture.time_s = (table[:, col] * (h.time_scale or 1.0)).tolist()
        else:
            setattr(capture, role, values)
    if "flagged" not in h.index:
        capture.flagged = [False] * len(table)
    capture.lines = list(lines)
    capture.field_columns = tuple(h.names[h.index[r]] for r in ("x", "y", "z") if r in h.index)
    if "ax" in h.index:
        capture.accel_columns = tuple(h.names[h.index[r]] for r in ACCEL_COLUMNS)
        if options.accel_frame is not None:
            raw = [table[:, h.index[r]] for r in ACCEL_COLUMNS]
            for board_axis, (k, sign) in zip(ACCEL_COLUMNS, options.accel_frame, strict=True):
                setattr(capture, board_axis, (sign * raw[k]).tolist())


_DATACLASS_CODE.close()  # the last dataclass of this module is made
