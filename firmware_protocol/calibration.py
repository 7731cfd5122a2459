"""The calibration record: what a calibration holds, as JSON and as the board's stored bytes.

PROTOCOL.md §5.1 is normative. Both forms carry the same fields and convert into each
other losslessly (floats are binary64 in both). The record is what the two-slot storage
(§5) keeps. Record format 2 is format 1 plus the calibration temperature, the measurement
mode and the record flags (FORCED); format 1 stays readable and counts as open loop, made at
an unknown temperature, not forced. Format 3 is format 2 plus each compensation coil's own
field-factor tempco; a record that holds none is written as format 2, byte for byte as before.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from . import precompiled

RECORD_FORMAT = 2
"""The format this tool writes for a record without a coil tempco (one with any is format 3)."""
RECORD_FORMAT_COIL_TEMPCO = 3
"""The format of a record that holds a coil tempco."""
RECORD_FORMATS = (1, 2, 3)
"""The formats this tool reads."""
AUTO_FORMAT = 0
"""``format`` left out: the lowest format that holds the fields, 2, or 3 with a coil tempco."""
MODEL_NAMES = ("NONE", "BIDIRECTIONAL", "ELLIPSE", "REFERENCE_ANGLE", "ELLIPSOID", "ELLIPSOID_ALIGNED")
MEASUREMENT_MODES = ("open_loop", "feedback")
"""Record byte 360: 0 open_loop, 1 feedback (PROTOCOL.md §5.1)."""
FLAG_FORCED = 0x01
"""Record byte 361, bit 0: written with --force past a failed check (another board's, implausible)."""
COIL_AXES = ("x", "y", "z")
COIL_TEMPCO_FIELDS = tuple(f"coil_tempco_{a}_pct_per_k" for a in COIL_AXES)
"""Record format 3, bytes 364/372/380: each compensation coil's field-factor tempco (%/K), NaN = not measured."""
COIL_TEMPCO_LIMIT_PCT_PER_K = 0.1
"""Largest |coil tempco| a record holds: ten times the note's 0.01 %/K is no coil's."""
NOMINAL_COIL_TEMPCO_PCT_PER_K = 0.01
"""The note's coil field-factor tempco (AN00022 §5.3), what a host uses for a coil the record leaves null."""
RECORD_UNITS = ("A/m", "kA/m", "T", "mT", "uT", "nT", "G", "mG", "Oe", "counts", "codes")
"""The field units a record may be in (PROTOCOL.md §5.1, field ranges): the units the host's fit reads; counts and
codes are a capture's raw ADC figures when it states no physical unit."""
MIN_ABS_DETERMINANT = 1e-12
"""A matrix whose determinant is this close to 0 is not invertible (§5.1)."""
_LAYOUT_1 = struct.Struct("<HBB3d9d9d9d5dId8s32s16s")
_EXTENSION_2 = struct.Struct("<dBBH")  # calibration_temperature_c, measurement_mode, flags, reserved (0)
_EXTENSION_3 = struct.Struct("<3d")  # coil_tempco_x/y/z_pct_per_k
_SIZES = {1: _LAYOUT_1.size, 2: _LAYOUT_1.size + _EXTENSION_2.size,
          3: _LAYOUT_1.size + _EXTENSION_2.size + _EXTENSION_3.size}
IDENTITY3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


class CalibrationRecordError(ValueError):
    """A calibration record (bytes or JSON) that does not hold a valid calibration."""


def coil_tempco_fields(tempcos: Mapping[str, float] | None) -> dict[str, Any]:
    """The record's three coil tempco fields (float or None) for tempcos by axis ('x', 'y', 'z'; one left out: None).

    Raises:
        CalibrationRecordError: a key that is not one of the coil axes.
    """
    given = dict(tempcos or {})
    unknown = sorted(set(given) - set(COIL_AXES))
    if unknown:
        raise CalibrationRecordError(f"coil tempco for axis {unknown[0]!r}: the coils are "
                                     f"{', '.join(COIL_AXES)}")
    return {name: given.get(axis) for axis, name in zip(COIL_AXES, COIL_TEMPCO_FIELDS)}


def _matrix(value: Any, name: str) -> tuple[tuple[float, ...], ...]:
    try:
        rows = tuple(tuple(float(x) for x in row) for row in value)
    except (TypeError, ValueError):
        raise CalibrationRecordError(f"{name} must be a 3x3 (or 2x2) matrix of numbers") from None
    if len(rows) == 2 and all(len(r) == 2 for r in rows):
        rows = ((rows[0][0], rows[0][1], 0.0), (rows[1][0], rows[1][1], 0.0), (0.0, 0.0, 1.0))
    if len(rows) != 3 or any(len(r) != 3 for r in rows) or not all(math.isfinite(x) for r in rows for x in r):
        raise CalibrationRecordError(f"{name} must be a 3x3 (or 2x2) matrix of finite numbers")
    return rows


def _text(value: Any, name: str, size: int) -> str:
    if not isinstance(value, str) or not value.isascii() or len(value) > size or "\x00" in value:
        raise CalibrationRecordError(f"{name} must be ASCII text of at most {size} characters")
    return value


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass(frozen=True)
class CalibrationRecord:
    """corrected = rotation @ matrix @ (m - offset); heading += heading_offset_deg (+ declination for true)."""

    model: str
    dims: int
    offset: tuple[float, ...]  # 2 or 3 given; always 3 after __post_init__
    matrix: tuple[tuple[float, ...], ...]
    rotation: tuple[tuple[float, ...], ...] = IDENTITY3
    accel_alignment: tuple[tuple[float, ...], ...] = IDENTITY3
    heading_offset_deg: float = 0.0
    declination_deg: float | None = None
    field_strength: float = 0.0
    residual_rms: float = 0.0
    coverage: float = 0.0
    n_points: int = 0
    created_unix_s: float = 0.0
    unit: str = "A/m"
    created_by: str = ""
    board_serial: str = ""
    calibration_temperature_c: float | None = None
    measurement_mode: str = "open_loop"
    forced: bool = False
    coil_tempco_x_pct_per_k: float | None = None  # format 3: the x coil's field-factor tempco; None: not measured
    coil_tempco_y_pct_per_k: float | None = None
    coil_tempco_z_pct_per_k: float | None = None
    format: int = AUTO_FORMAT  # left out: 2, or 3 when a coil tempco is set (after __post_init__ always 1, 2 or 3)
    report: dict[str, Any] = field(default_factory=dict, compare=False)  # JSON only: gates, notes; not stored

    def __post_init__(self) -> None:
        # raises CalibrationRecordError naming the first field that is wrong
        self._check_format_fields()
        self._check_geometry()
        self._check_numbers()
        self._check_coil_tempcos()

    def _check_format_fields(self) -> None:
        """Format, measurement mode, forced mark and calibration temperature (record format 2)."""
        if isinstance(self.format, bool) or not isinstance(self.format, int):
            raise CalibrationRecordError("format must be a whole number")
        tempco = any(getattr(self, name) is not None for name in COIL_TEMPCO_FIELDS)
        if self.format == AUTO_FORMAT:
            object.__setattr__(self, "format", RECORD_FORMAT_COIL_TEMPCO if tempco else RECORD_FORMAT)
        if self.format not in RECORD_FORMATS:
            raise CalibrationRecordError(f"record format {self.format}; this tool reads formats "
                                         f"{', '.join(str(f) for f in RECORD_FORMATS)}")
        if self.measurement_mode not in MEASUREMENT_MODES:
            raise CalibrationRecordError(f"measurement_mode {self.measurement_mode!r} is not one of "
                                         f"{', '.join(MEASUREMENT_MODES)}")
        if not isinstance(self.forced, bool):
            raise CalibrationRecordError("forced must be true or false")
        if self.calibration_temperature_c is not None:
            try:
                t = float(self.calibration_temperature_c)
            except (TypeError, ValueError):
                raise CalibrationRecordError("calibration_temperature_c must be a number or null") from None
            if not -273.15 <= t <= 1000.0:
                raise CalibrationRecordError("calibration_temperature_c must be within -273.15..1000 or null")
            object.__setattr__(self, "calibration_temperature_c", t)
        if self.format == 1 and (self.measurement_mode != "open_loop" or self.forced
                                 or self.calibration_temperature_c is not None):
            raise CalibrationRecordError("record format 1 holds no calibration temperature, measurement mode "
                                         f"or forced mark: use format {3 if tempco else 2}")

    def _check_coil_tempcos(self) -> None:
        """Each coil's field-factor tempco (format 3): finite, within the limit, only where it means something."""
        limit = COIL_TEMPCO_LIMIT_PCT_PER_K
        for axis, name in zip(COIL_AXES, COIL_TEMPCO_FIELDS):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise CalibrationRecordError(f"{name} must be a number (%/K) or null")
            value = float(value)
            if not math.isfinite(value) or abs(value) > limit:
                raise CalibrationRecordError(
                    f"{name} {value:g} %/K is not within -{limit:g}..{limit:g} %/K (the note's coil tempco is "
                    f"{NOMINAL_COIL_TEMPCO_PCT_PER_K:g} %/K); give the measured figure or null")
            if self.format < RECORD_FORMAT_COIL_TEMPCO:
                raise CalibrationRecordError(f"record format {self.format} holds no coil tempco ({name} is set): "
                                             f"use format {RECORD_FORMAT_COIL_TEMPCO} or leave format out")
            if self.measurement_mode != "feedback":
                raise CalibrationRecordError(f"{name} is set in an {self.measurement_mode} record: a coil's tempco "
                                             f"corrects feedback readings only; use measurement_mode feedback "
                                             f"or leave it null")
            if axis == "z" and self.dims == 2:
                raise CalibrationRecordError(f"{name} is set in a 2-D record (dims 2, no z coil): leave it null "
                                             f"or make a 3-D record")
            object.__setattr__(self, name, value)

    def measured_coil_tempcos(self) -> dict[str, float]:
        """Each coil's measured field-factor tempco (%/K) by axis ('x', 'y', 'z'), only the ones the record holds."""
        out: dict[str, float] = {}
        for axis, name in zip(COIL_AXES, COIL_TEMPCO_FIELDS):
            value = getattr(self, name)
            if value is not None:
                out[axis] = float(value)
        return out

    def with_coil_tempcos(self, tempcos: Mapping[str, float] | None) -> CalibrationRecord:
        """This record holding these coil tempcos (%/K by axis 'x', 'y', 'z'; the others null), as format 3.

        With none (None or empty) it holds none and is format 2 again (a format 1 record stays format 1).

        Raises:
            CalibrationRecordError: an axis other than x, y, z, or a tempco the record cannot hold.
        """
        values = coil_tempco_fields(tempcos)
        if any(v is not None for v in values.values()):
            fmt = RECORD_FORMAT_COIL_TEMPCO
        else:
            fmt = min(self.format, RECORD_FORMAT)
        return dataclasses.replace(self, format=fmt, **values)

    def _check_geometry(self) -> None:
        """Model, dimensions, offset and the three matrices."""
        if self.model not in MODEL_NAMES:
            raise CalibrationRecordError(f"model {self.model!r} is not one of {', '.join(MODEL_NAMES)}")
        if self.dims not in (2, 3):
            raise CalibrationRecordError(f"dims {self.dims} must be 2 or 3")
        try:
            offset = tuple(float(x) for x in self.offset)
        except (TypeError, ValueError):
            raise CalibrationRecordError("offset must hold 2 or 3 numbers") from None
        if len(offset) == 2:
            offset = offset + (0.0,)
        if len(offset) != 3 or not all(math.isfinite(x) for x in offset):
            raise CalibrationRecordError("offset must hold 2 or 3 finite numbers")
        object.__setattr__(self, "offset", offset)
        for name in ("matrix", "rotation", "accel_alignment"):
            object.__setattr__(self, name, _matrix(getattr(self, name), name))

    def _check_numbers(self) -> None:
        """The scalar figures, declination, point count and the text fields."""
        for name in ("heading_offset_deg", "field_strength", "residual_rms", "coverage", "created_unix_s"):
            try:
                value = float(getattr(self, name))
            except (TypeError, ValueError):
                raise CalibrationRecordError(f"{name} must be a number") from None
            if not math.isfinite(value):
                raise CalibrationRecordError(f"{name} must be a finite number")
            object.__setattr__(self, name, value)
        if self.declination_deg is not None:
            try:
                d = float(self.declination_deg)
            except (TypeError, ValueError):
                raise CalibrationRecordError("declination_deg must be a number or null") from None
            if not -180.0 <= d <= 180.0:
                raise CalibrationRecordError("declination_deg must be within -180..180 or null")
            object.__setattr__(self, "declination_deg", d)
        if not isinstance(self.n_points, int) or not 0 <= self.n_points < 2 ** 32:
            raise CalibrationRecordError("n_points must be a whole number 0..2^32-1")
        _text(self.unit, "unit", 8)
        _text(self.created_by, "created_by", 32)
        _text(self.board_serial, "board_serial", 16)

    def range_problem(self) -> str:
        """The first field outside its range of PROTOCOL.md §5.1, or "" for a record within them all.

        Beyond what every record is checked for when made: a heading offset beyond ±180, a field strength
        not > 0, an unknown unit, a matrix that is not invertible, text that is not printable ASCII. A host
        reading a record from a file, or about to write one, refuses it with this.
        """
        if not -180.0 <= self.heading_offset_deg <= 180.0:
            return f"heading_offset_deg {self.heading_offset_deg:.6g} is outside -180..+180 degrees"
        if not self.field_strength > 0.0:
            return f"field_strength {self.field_strength:.6g} must be above 0 (the field the fit found, in {self.unit})"
        if not self.residual_rms >= 0.0:
            return f"residual_rms {self.residual_rms:.6g} must be 0 or more"
        if not 0.0 <= self.coverage <= 1.0:
            return f"coverage {self.coverage:.6g} must be within 0..1"
        if self.unit not in RECORD_UNITS:
            return f"unit {self.unit!r} is not a field unit ({', '.join(RECORD_UNITS)})"
        for name in ("matrix", "rotation", "accel_alignment"):
            m = getattr(self, name)
            det = (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                   + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))
            if not math.isfinite(det):
                return f"the {name} has entries beyond what a determinant can be computed of ({det:.3g})"
            if not abs(det) > MIN_ABS_DETERMINANT:
                return f"the {name} is singular (determinant {det:.3g}): not invertible, it cannot correct a reading"
        for name in ("created_by", "board_serial"):
            text = getattr(self, name)
            if any(not 0x20 <= ord(c) <= 0x7E for c in text):
                return f"{name} {text!r} holds characters other than printable ASCII"
        return ""

    def check_ranges(self) -> CalibrationRecord:
        """This record, or CalibrationRecordError naming the first field outside its range (§5.1)."""
        problem = self.range_problem()
        if problem:
            raise CalibrationRecordError(problem)
        return self

    # --- bytes -----------------------------------------------------------------------------------
    @property
    def size(self) -> int:
        """The packed record's size in bytes for its format."""
        return _SIZES[self.format]

    def pack(self) -> bytes:
        """The record as stored in the board (PROTOCOL.md §5.1)."""
        def flat(m: tuple[tuple[float, ...], ...]) -> list[float]:
            return [x for row in m for x in row]

        base = _LAYOUT_1.pack(self.format, MODEL_NAMES.index(self.model), self.dims, *self.offset,
                            *flat(self.matrix), *flat(self.rotation), *flat(self.accel_alignment),
                            self.heading_offset_deg, math.nan if self.declination_deg is None else self.declination_deg,
                            self.field_strength, self.residual_rms, self.coverage, self.n_points,
                            self.created_unix_s, self.unit.encode(), self.created_by.encode(),
                            self.board_serial.encode())
        if self.format == 1:
            return base
        temp = self.calibration_temperature_c
        base += _EXTENSION_2.pack(math.nan if temp is None else temp, MEASUREMENT_MODES.index(self.measurement_mode),
                                  FLAG_FORCED if self.forced else 0, 0)
        if self.format == 2:
            return base
        return base + _EXTENSION_3.pack(*(math.nan if getattr(self, n) is None else getattr(self, n)
                                          for n in COIL_TEMPCO_FIELDS))

    @classmethod
    def unpack(cls, data: bytes) -> CalibrationRecord:
        """The record stored in a slot.

        Raises:
            CalibrationRecordError: the bytes are not a record of a known format, or its values are invalid.
        """
        if len(data) < 2:
            raise CalibrationRecordError(f"record of {len(data)} bytes is too short to hold its format")
        fmt = struct.unpack_from("<H", data)[0]
        if fmt not in _SIZES:
            raise CalibrationRecordError(f"record format {fmt}; this tool reads formats "
                                         f"{', '.join(str(f) for f in RECORD_FORMATS)}")
        if len(data) != _SIZES[fmt]:
            raise CalibrationRecordError(f"record of {len(data)} bytes, format {fmt} has {_SIZES[fmt]}")
        v = _LAYOUT_1.unpack_from(data)
        model, dims = v[1], v[2]
        extra: dict[str, Any] = {}
        if fmt >= 2:
            temp, mode, flags, reserved = _EXTENSION_2.unpack_from(data, _LAYOUT_1.size)
            if reserved:
                raise CalibrationRecordError(f"reserved field (bytes 362..363) is 0x{reserved:04x}, it must be 0 "
                                             f"(PROTOCOL.md 5.1)")
            if mode >= len(MEASUREMENT_MODES):
                raise CalibrationRecordError(f"measurement mode code {mode} is unknown")
            if flags & ~FLAG_FORCED:
                raise CalibrationRecordError(f"record flags 0x{flags:02x} hold bits this tool does not know")
            extra = {"calibration_temperature_c": None if math.isnan(temp) else temp,
                     "measurement_mode": MEASUREMENT_MODES[mode], "forced": bool(flags & FLAG_FORCED)}
        if fmt >= 3:
            tempcos = _EXTENSION_3.unpack_from(data, _LAYOUT_1.size + _EXTENSION_2.size)
            extra.update({n: None if math.isnan(t) else t for n, t in zip(COIL_TEMPCO_FIELDS, tempcos)})
        if model >= len(MODEL_NAMES):
            raise CalibrationRecordError(f"model code {model} is unknown")
        def mat(a: int) -> Any:
            return tuple(tuple(v[a + 3 * i:a + 3 * i + 3]) for i in range(3))

        def text(b: bytes) -> str:
            return b.split(b"\x00", 1)[0].decode("ascii", "replace")

        decl = v[34]
        return cls(model=MODEL_NAMES[model], dims=dims, offset=tuple(v[3:6]), matrix=mat(6), rotation=mat(15),
                   accel_alignment=mat(24), heading_offset_deg=v[33],
                   declination_deg=None if math.isnan(decl) else decl, field_strength=v[35], residual_rms=v[36],
                   coverage=v[37], n_points=v[38], created_unix_s=v[39], unit=text(v[40]), created_by=text(v[41]),
                   board_serial=text(v[42]), format=fmt, **extra)

    # --- JSON ------------------------------------------------------------------------------------
    def to_json_dict(self) -> dict[str, Any]:
        """The record as JSON-ready data (lossless: from_json_dict reads it back equal)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                value = [list(row) if isinstance(row, tuple) else row for row in value]
            out[f.name] = value
        if not self.report:
            out.pop("report")
        if self.format < RECORD_FORMAT_COIL_TEMPCO:  # format 1/2 JSON stays as it was: no coil tempco keys
            for name in COIL_TEMPCO_FIELDS:
                out.pop(name)
        return out

    @classmethod
    def from_json_dict(cls, data: Any) -> CalibrationRecord:
        """The record of a JSON calibration file.

        Raises:
            CalibrationRecordError: a key is missing or unknown, or a value is of the wrong kind or out of range.
        """
        if not isinstance(data, dict):
            raise CalibrationRecordError("a calibration file holds one JSON object")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise CalibrationRecordError(f"unknown key {unknown[0]!r} in the calibration")
        missing = [k for k in ("model", "dims", "offset", "matrix") if k not in data]
        if missing:
            raise CalibrationRecordError(f"the calibration lacks {missing[0]!r}")
        kwargs = dict(data)
        _check_json_kinds(kwargs)
        try:
            record = cls(**kwargs)
        except (TypeError, ValueError) as exc:
            if isinstance(exc, CalibrationRecordError):
                raise
            raise CalibrationRecordError(f"malformed calibration: {exc}") from None
        return record.check_ranges()


def _check_json_kinds(kwargs: dict[str, Any]) -> None:
    """Refuse a JSON value of the wrong kind where the constructor would coerce it (a bool as a number, ...)."""
    if not isinstance(kwargs.get("report", {}), dict):
        raise CalibrationRecordError("report must be an object")
    for key in ("dims", "n_points", "format"):
        if key in kwargs and (isinstance(kwargs[key], bool) or not isinstance(kwargs[key], int)):
            raise CalibrationRecordError(f"{key} must be a whole number")
    if "format" in kwargs and kwargs["format"] not in RECORD_FORMATS:  # 0 (AUTO_FORMAT) is no file's format
        raise CalibrationRecordError(f"record format {kwargs['format']}; this tool reads formats "
                                     f"{', '.join(str(f) for f in RECORD_FORMATS)}")
    if "forced" in kwargs and not isinstance(kwargs["forced"], bool):
        raise CalibrationRecordError("forced must be true or false")
    for key in ("model", "unit", "created_by", "board_serial", "measurement_mode"):
        if key in kwargs and not isinstance(kwargs[key], str):
            raise CalibrationRecordError(f"{key} must be text")


RECORD_SIZE = _SIZES[RECORD_FORMAT]
"""Bytes of a record of the format this tool writes."""
RECORD_SIZES = dict(_SIZES)


_DATACLASS_CODE.close()  # the last dataclass of this module is made
