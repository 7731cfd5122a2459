"""The calibration record: what a calibration holds, as JSON and as the board's stored bytes.

PROTOCOL.md §5.1 is normative. Both forms carry the same fields and convert into each
other losslessly (floats are binary64 in both). The record is what the two-slot storage
(§5) keeps. Record format 2 (the one written) is format 1 plus the calibration
temperature, the measurement mode and the record flags (FORCED); format 1 stays readable
and counts as open loop, made at an unknown temperature, not forced.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field, fields
from typing import Any

RECORD_FORMAT = 2
"""The format this tool writes."""
RECORD_FORMATS = (1, 2)
"""The formats this tool reads."""
MODEL_NAMES = ("NONE", "BIDIRECTIONAL", "ELLIPSE", "REFERENCE_ANGLE", "ELLIPSOID", "ELLIPSOID_ALIGNED")
MEASUREMENT_MODES = ("open_loop", "feedback")
"""Record byte 360: 0 open_loop, 1 feedback (PROTOCOL.md §5.1)."""
FLAG_FORCED = 0x01
"""Record byte 361, bit 0: written with --force past a failed check (another board's, implausible)."""
_LAYOUT_1 = struct.Struct("<HBB3d9d9d9d5dId8s32s16s")
_EXTENSION_2 = struct.Struct("<dBBH")  # calibration_temperature_c, measurement_mode, flags, reserved (0)
_SIZES = {1: _LAYOUT_1.size, 2: _LAYOUT_1.size + _EXTENSION_2.size}
IDENTITY3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


class CalibrationRecordError(ValueError):
    """A calibration record (bytes or JSON) that does not hold a valid calibration."""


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
    format: int = RECORD_FORMAT
    report: dict[str, Any] = field(default_factory=dict, compare=False)  # JSON only: gates, notes; not stored

    def __post_init__(self) -> None:
        # raises CalibrationRecordError naming the first field that is wrong
        self._check_format_fields()
        self._check_geometry()
        self._check_numbers()

    def _check_format_fields(self) -> None:
        """Format, measurement mode, forced mark and calibration temperature (record format 2)."""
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
                                         "or forced mark: use format 2")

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
        return base + _EXTENSION_2.pack(math.nan if temp is None else temp,
                                        MEASUREMENT_MODES.index(self.measurement_mode),
                                        FLAG_FORCED if self.forced else 0, 0)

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
        if fmt == 2:
            temp, mode, flags, _reserved = _EXTENSION_2.unpack_from(data, _LAYOUT_1.size)
            if mode >= len(MEASUREMENT_MODES):
                raise CalibrationRecordError(f"measurement mode code {mode} is unknown")
            if flags & ~FLAG_FORCED:
                raise CalibrationRecordError(f"record flags 0x{flags:02x} hold bits this tool does not know")
            extra = {"calibration_temperature_c": None if math.isnan(temp) else temp,
                     "measurement_mode": MEASUREMENT_MODES[mode], "forced": bool(flags & FLAG_FORCED)}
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
        if not isinstance(kwargs.get("report", {}), dict):
            raise CalibrationRecordError("report must be an object")
        for key in ("dims", "n_points", "format"):
            if key in kwargs and (isinstance(kwargs[key], bool) or not isinstance(kwargs[key], int)):
                raise CalibrationRecordError(f"{key} must be a whole number")
        if "forced" in kwargs and not isinstance(kwargs["forced"], bool):
            raise CalibrationRecordError("forced must be true or false")
        for key in ("model", "unit", "created_by", "board_serial", "measurement_mode"):
            if key in kwargs and not isinstance(kwargs[key], str):
                raise CalibrationRecordError(f"{key} must be text")
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:
            if isinstance(exc, CalibrationRecordError):
                raise
            raise CalibrationRecordError(f"malformed calibration: {exc}") from None


RECORD_SIZE = _SIZES[RECORD_FORMAT]
"""Bytes of a record of the format this tool writes."""
RECORD_SIZES = dict(_SIZES)
