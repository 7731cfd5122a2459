"""Simulated-board configuration: every key, its type, default and meaning, in one table.

A configuration is built from the defaults (the ``typical`` board), then a profile
(a built-in name or a TOML file), then URL query parameters. An unknown key or a
malformed value raises MockConfigError naming the key and what would be right.
"""

from __future__ import annotations

import math
import urllib.parse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from firmware_protocol import precompiled

from .config_types import MockConfig

PROFILE_DIR = Path(__file__).with_name("profiles")
BUILTIN_PROFILES = ("ideal", "typical", "worst", "conformance")


class MockConfigError(ValueError):
    """A mock:// port string, profile or key value is not acceptable."""


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass(frozen=True)
class KeySpec:
    name: str
    kind: type
    default: Any
    doc: str
    check: Callable[[Any], bool] | None = None
    expect: str = ""
    link: str = ""  # "serial" or "i2c" when the key means something on one link only


_DATACLASS_CODE.close()  # the last dataclass of this module is made


def _nonneg(v: float) -> bool:
    return v >= 0 and math.isfinite(v)


def _finite(v: float) -> bool:
    return math.isfinite(v)


def _positive(v: float) -> bool:
    return v > 0 and math.isfinite(v)


def _mutant_names() -> tuple[str, ...]:
    from .mutants import MUTANTS
    return tuple(MUTANTS)


def _rate(v: float) -> bool:
    return 0.0 <= v <= 1.0


KEYS: tuple[KeySpec, ...] = (
    # board and front end
    KeySpec("serial_number", str, "", "board serial number; empty: derived from the seed",
            lambda v: len(v.encode("ascii", "replace")) <= 16 and v.isascii(), "up to 16 ASCII characters"),
    KeySpec("axes", str, "xy", "fitted field axes: xy (KMZ52) or xyz (KMZ52 + KMZ51)",
            lambda v: v in ("xy", "xyz"), "xy or xyz"),
    KeySpec("accelerometer", bool, False, "accelerometer fitted"),
    KeySpec("supply_v", float, 5.0, "bridge supply voltage", _positive, "a positive number"),
    KeySpec("preamp_gain", float, 100.0, "nominal pre-amplifier gain", _positive, "a positive number"),
    KeySpec("adc_bits", int, 16, "ADC resolution", lambda v: 8 <= v <= 24, "8..24"),
    KeySpec("adc_full_scale_v", float, 2.048, "ADC input range is +/- this", _positive, "a positive number"),
    KeySpec("dac_bits", int, 16, "compensation DAC resolution", lambda v: 8 <= v <= 24, "8..24"),
    KeySpec("dac_full_scale_ma", float, 10.0, "compensation current range is +/- this per coil",
            _positive, "a positive number"),
    KeySpec("coil_field_factor_a_per_m_per_ma", float, 22.0, "compensation coil field factor at 25 degC",
            _positive, "a positive number"),
    KeySpec("coil_tempco_pct_per_k", float, 0.01, "coil field factor temperature coefficient, nominal (the "
            "note's 0.01 %/K); each coil's own is drawn within coil_tempco_tol_pct_per_k of it", _finite, "a number"),
    KeySpec("flip_current_a", float, 1.0, "flip pulse current", _positive, "a positive number"),
    KeySpec("flip_coil", str, "ok", "flip coil state: ok or dead (a flip pulse does nothing)",
            lambda v: v in ("ok", "dead"), "ok or dead"),
    KeySpec("conversion_time_us", int, 100, "ADC conversion time", lambda v: 1 <= v <= 1_000_000,
            "1..1000000"),
    KeySpec("flip_settle_us", int, 50, "settling time after a flip pulse", lambda v: 0 <= v <= 1_000_000,
            "0..1000000"),
    KeySpec("temperature_sensor", bool, True, "a temperature sensor is fitted (false: READ_TEMPERATURE is "
            "NOT_FITTED, stream samples carry -32768)"),
    KeySpec("calibration_storage", bool, True, "calibration storage is fitted (false: every CAL_ request is "
            "NOT_FITTED, cal_capacity 0)"),
    KeySpec("cal_capacity", int, 1008, "largest calibration record the storage holds (IDENTIFY cal_capacity); "
            "each of the two slots is the 16-byte header and this many bytes (PROTOCOL.md 5), as on a small part",
            lambda v: 64 <= v <= 1008, "64..1008"),
    KeySpec("max_payload", int, 1024, "largest payload the board sends or accepts; below 1024 the board speaks "
            "protocol version 2 only (PROTOCOL.md 2.4)", lambda v: 74 <= v <= 1024, "74..1024"),
    KeySpec("max_averaging", int, 0, "averaging limit the board advertises (0: the most its ADC allows, "
            "min(65535, 2^(32-adc_bits)))", lambda v: 0 <= v <= 65535, "0..65535"),
    KeySpec("boot_ms", float, 0.0, "deaf time after power-up and after RESET: bytes sent meanwhile are lost",
            lambda v: 0 <= v <= 10_000, "0..10000"),
    KeySpec("reply_overtakes_stream", bool, False, "a reply goes out before stream frames still waiting in the "
            "transmit buffer (a priority queue; PROTOCOL.md 4.10), also without line_baud", link="serial"),
    # sensor (KMZ52 / KMZ51 data-sheet figures by default)
    KeySpec("sensitivity_mv_per_v_per_ka_per_m", float, 16.0, "nominal bridge sensitivity at 25 degC",
            _positive, "a positive number"),
    KeySpec("sensitivity_tempco_pct_per_k", float, -0.31, "bridge sensitivity temperature coefficient, nominal "
            "(the note's -0.31 %/K); each axis's own is drawn within sensitivity_tempco_tol_pct_per_k of it",
            _finite, "a number"),
    KeySpec("linear_range_a_per_m", float, 200.0, "field magnitude up to which the bridge is linear",
            _positive, "a positive number"),
    KeySpec("saturation_a_per_m", float, 300.0, "asymptotic sensed field beyond the linear range",
            _positive, "a positive number"),
    KeySpec("upset_field_a_per_m", float, 1000.0,
            "field against the magnetisation, along the easy axis, that flips a sensor unprompted",
            _positive, "a positive number"),
    KeySpec("hysteresis_a_per_m", float, 0.3,
            "residual field error after an excursion beyond the linear range, until the next flip",
            _nonneg, "a non-negative number"),
    KeySpec("noise_a_per_m", float, 0.02, "RMS field noise per axis per conversion", _nonneg,
            "a non-negative number"),
    KeySpec("accel_noise_g", float, 0.0005, "RMS accelerometer noise per axis per reading", _nonneg,
            "a non-negative number"),
    # tolerances drawn per board (the seed chooses the board)
    KeySpec("draw", str, "uniform", "how toleranced values are drawn: uniform within, or limit (at it)",
            lambda v: v in ("uniform", "limit"), "uniform or limit"),
    KeySpec("offset_tol_mv_per_v", float, 1.5, "bridge offset tolerance at 25 degC", _nonneg,
            "a non-negative number"),
    KeySpec("offset_drift_tol_uv_per_v_per_k", float, 3.0, "bridge offset drift tolerance", _nonneg,
            "a non-negative number"),
    KeySpec("beta_tol_deg", float, 2.0, "non-orthogonality tolerance", _nonneg, "a non-negative number"),
    KeySpec("delta_s_tol_pct", float, 5.0, "sensitivity difference tolerance between channels", _nonneg,
            "a non-negative number"),
    KeySpec("gain_tol_pct", float, 1.0, "pre-amplifier gain tolerance", _nonneg, "a non-negative number"),
    KeySpec("misalignment_tol_deg", float, 1.0, "KMZ51 and accelerometer mounting misalignment", _nonneg,
            "a non-negative number"),
    KeySpec("hard_iron_tol_pct", float, 20.0, "hard-iron field magnitude, % of the horizontal field",
            _nonneg, "a non-negative number"),
    KeySpec("sensitivity_tempco_tol_pct_per_k", float, 0.05, "per-axis spread of the sensitivity tempco around "
            "sensitivity_tempco_pct_per_k", _nonneg, "a non-negative number"),
    KeySpec("coil_tempco_tol_pct_per_k", float, 0.001, "per-coil spread of the coil field factor tempco around "
            "coil_tempco_pct_per_k (the coils share one die: small)", _nonneg, "a non-negative number"),
    KeySpec("soft_iron_tol_pct", float, 5.0, "soft-iron matrix deviation from identity, %", _nonneg,
            "a non-negative number"),
    # explicit values, overriding the draw (NaN: drawn)
    KeySpec("beta_deg", float, math.nan, "non-orthogonality of the y sensor towards +x"),
    KeySpec("delta_s_pct", float, math.nan, "y channel sensitivity relative to x, %"),
    KeySpec("offset_x_mv_per_v", float, math.nan, "x bridge offset at 25 degC"),
    KeySpec("offset_y_mv_per_v", float, math.nan, "y bridge offset at 25 degC"),
    KeySpec("offset_z_mv_per_v", float, math.nan, "z bridge offset at 25 degC"),
    KeySpec("hard_iron_x_a_per_m", float, math.nan, "hard-iron field, board x"),
    KeySpec("hard_iron_y_a_per_m", float, math.nan, "hard-iron field, board y"),
    KeySpec("hard_iron_z_a_per_m", float, math.nan, "hard-iron field, board z"),
    # environment and attitude (also settable at run time)
    KeySpec("earth_field_a_per_m", float, 48.0, "earth field strength (48 A/m: the note's Hamburg)",
            lambda v: 0 <= v <= 1e5, "0..100000"),
    KeySpec("inclination_deg", float, 67.0, "earth field inclination, positive down",
            lambda v: -90 <= v <= 90, "-90..90"),
    KeySpec("declination_deg", float, 0.0, "declination, east positive", lambda v: -180 <= v <= 180,
            "-180..180"),
    KeySpec("heading_deg", float, 0.0, "magnetic heading, clockwise from magnetic north", _finite,
            "a number"),
    KeySpec("pitch_deg", float, 0.0, "pitch, nose up positive", lambda v: -90 <= v <= 90, "-90..90"),
    KeySpec("roll_deg", float, 0.0, "roll, right side down positive", lambda v: -180 <= v <= 180,
            "-180..180"),
    KeySpec("temperature_c", float, 25.0, "board temperature", lambda v: -60 <= v <= 150, "-60..150"),
    KeySpec("magnet_a_per_m", float, 0.0, "field of a magnet near the board, along board (x+y)/sqrt2",
            lambda v: 0 <= v <= 1e5, "0..100000"),
    # simulation
    KeySpec("seed", int, 1, "random seed: chooses the board's drawn values and its noise",
            lambda v: 0 <= v < 2**63, "0..2^63-1"),
    KeySpec("simulated_time", bool, False, "the host that opens this port in its own process and the board share a "
            "simulated clock: boot, conversions, settling, a stream's seconds and reply timeouts pass at once, none "
            "costs real time (in-process mock:// and mock-i2c:// only; a simulator process serves in real time)"),
    KeySpec("nvm_file", str, "", "file keeping the board's non-volatile memory between runs; empty: in memory"),
    KeySpec("tx_buffer_bytes", int, 65536, "board transmit buffer (serial) or FIFO (I2C); stream samples "
            "that do not fit are dropped", lambda v: 1024 <= v <= 1 << 26, "1024..67108864"),
    KeySpec("power_cut_at_byte", int, 0, "lose power at the Nth byte programmed by the next calibration write "
            "(0: never); the board then stays dead until power-cycled", lambda v: v >= 0, "0 or more"),
    KeySpec("line_baud", int, 0, "pace the serial output as a UART at this baud rate, 8N1 (0: as fast as the host "
            "reads)", lambda v: v == 0 or 300 <= v <= 20_000_000, "0, or 300..20000000", link="serial"),
    KeySpec("temperature_ramp_c_per_s", float, 0.0, "the board warms (or cools) at this rate from the start, like "
            "a board in a climate chamber", lambda v: abs(v) <= 10, "-10..10"),
    # faults
    KeySpec("byte_drop_rate", float, 0.0, "probability that a byte on the serial line is lost (either direction)",
            _rate, "0..1", link="serial"),
    KeySpec("byte_corrupt_rate", float, 0.0, "probability that a byte on the serial line has a bit flipped",
            _rate, "0..1", link="serial"),
    KeySpec("mutant", str, "", "a planted bug for mutation testing of the conformance checker (mocks/mutants.py; "
            "empty: none)", lambda v: v == "" or v in _mutant_names(), "empty or a name of mocks/mutants.py"),
    KeySpec("control_idle_s", float, 10.0, "a control connection silent this long is closed (PROTOCOL.md 8 "
            "R8-idle: 10 s)", lambda v: 0.05 <= v <= 3600, "0.05..3600"),
    KeySpec("stall_ms", float, 0.0, "every reply is delayed by this long (a slow or busy board)",
            lambda v: 0 <= v <= 60_000, "0..60000", link="serial"),
    KeySpec("reset_every", int, 0, "the board resets itself after every N commands (0: never)", lambda v: v >= 0,
            "0 or more"),
    KeySpec("hang_after", int, 0, "the firmware hangs at its Nth command (once): no answer, ever, until the "
            "board is power-cycled (0: never)", lambda v: v >= 0, "0 or more"),
    KeySpec("upset_flip_after", int, 0, "a disturbing field flips the x sensor unprompted at the Nth reading "
            "(0: never)", lambda v: v >= 0, "0 or more"),
    KeySpec("unplug_after", int, 0, "the port goes away after N commands (0: never)", lambda v: v >= 0, "0 or more"),
    KeySpec("replug_after", float, 0.0, "seconds after an unplug at which the port comes back (0: never)",
            lambda v: 0 <= v <= 3600, "0..3600"),
    # I2C target
    KeySpec("board_address", int, 0x2C, "7-bit I2C address the simulated board answers at",
            lambda v: 0x08 <= v <= 0x77, "0x08..0x77", link="i2c"),
    KeySpec("nack_rate", float, 0.0, "probability that a transfer is NACKed", _rate, "0..1", link="i2c"),
    KeySpec("nack_at", int, 0, "from the Nth transfer on, every transfer NACKs in its data phase (0: never)",
            lambda v: v >= 0, "0 or more", link="i2c"),
    KeySpec("bit_flip_rate", float, 0.0, "probability that a transferred bit is flipped (either direction)",
            _rate, "0..1", link="i2c"),
)

KEY_BY_NAME: dict[str, KeySpec] = {k.name: k for k in KEYS}
RUNTIME_KEYS = ("heading_deg", "pitch_deg", "roll_deg", "temperature_c", "magnet_a_per_m",
                "earth_field_a_per_m", "inclination_deg", "declination_deg")


_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def _to_bool(value: Any, spec: KeySpec) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in _TRUE + _FALSE:
        return value.lower() in _TRUE
    raise ValueError


def _to_int(value: Any, spec: KeySpec) -> int:
    if isinstance(value, (bool, float)):
        raise ValueError
    return int(value, 0) if isinstance(value, str) else int(value)


def _to_float(value: Any, spec: KeySpec) -> float:
    if isinstance(value, bool):
        raise ValueError
    out = float(value)
    if math.isnan(out) and not math.isnan(spec.default):  # NaN means "drawn" only where the default is NaN
        raise ValueError
    return out


def _to_str(value: Any, spec: KeySpec) -> str:
    if not isinstance(value, str):
        raise ValueError
    return value


# one converter per kind of key, and how a refusal names that kind
_CONVERTERS: dict[type, tuple[Callable[[Any, KeySpec], Any], str]] = {
    bool: (_to_bool, "true or false"), int: (_to_int, "an integer"), float: (_to_float, "a number"),
    str: (_to_str, "a string"),
}


def _coerce(spec: KeySpec, value: Any, origin: str) -> Any:
    convert, kind = _CONVERTERS[spec.kind]
    try:
        out = convert(value, spec)
    except (ValueError, TypeError):
        raise MockConfigError(f"{_where(origin)}{spec.name}={value!r} is not {kind}") from None
    if spec.check is not None and not (isinstance(out, float) and math.isnan(out)) and not spec.check(out):
        raise MockConfigError(f"{_where(origin)}{spec.name}={value!r} is out of range, expected {spec.expect}")
    return out


def _where(origin: str) -> str:
    return f"{origin}: " if origin else ""


def did_you_mean(word: str, known: Sequence[str]) -> str:
    """' (did you mean X?)' with the closest of ``known`` to a mistyped ``word``, or ''."""
    import difflib  # the suggestion is for a mistake; a right word never loads it
    close = difflib.get_close_matches(word, list(known), n=3, cutoff=0.6)
    return f" (did you mean {' or '.join(close)}?)" if close else ""


def _unknown(key: str, origin: str) -> MockConfigError:
    hint = did_you_mean(key, [k.name for k in KEYS] + ["profile"])
    return MockConfigError(f"{_where(origin)}unknown key {key!r}{hint}; 'compass-bench mock --keys' lists them")


def load_profile(profile: str) -> dict[str, Any]:
    """Keys of a built-in profile name or a TOML file path, validated."""
    import tomllib  # a profile's; a plain mock:// port needs no TOML parser
    if profile in BUILTIN_PROFILES:
        path = PROFILE_DIR / f"{profile}.toml"
        origin = f"profile {profile}"
    else:
        path = Path(profile)
        origin = f"profile {profile}"
        if not path.is_file():
            raise MockConfigError(
                f"profile {profile!r} is neither a built-in ({', '.join(BUILTIN_PROFILES)}) nor a TOML file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise MockConfigError(f"{origin}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise MockConfigError(f"{origin}: not valid TOML: {exc}") from None
    out: dict[str, Any] = {}
    base = data.pop("profile", None)
    if base is not None:
        if base not in BUILTIN_PROFILES or path.parent == PROFILE_DIR:
            raise MockConfigError(f"{origin}: profile = {base!r} must name a built-in profile "
                                  f"({', '.join(BUILTIN_PROFILES)})")
        out.update(load_profile(base))
    for key, value in data.items():
        spec = KEY_BY_NAME.get(key)
        if spec is None:
            raise _unknown(key, origin)
        out[key] = _coerce(spec, value, origin)
    return out


def build_config(params: dict[str, Any], origin: str = "", link: str = "serial") -> MockConfig:
    """Defaults, then the profile named in ``params`` (if any), then the other params."""
    config: dict[str, Any] = {k.name: k.default for k in KEYS}
    params = dict(params)
    profile = params.pop("profile", None)
    if profile is not None:
        config.update(load_profile(str(profile)))
    for key, value in params.items():
        spec = KEY_BY_NAME.get(key)
        if spec is None:
            raise _unknown(key, origin)
        if spec.link and spec.link != link:
            other = "mock-i2c://" if spec.link == "i2c" else "mock://"
            raise MockConfigError(f"{_where(origin)}{key} applies to the {spec.link} link only ({other})")
        config[key] = _coerce(spec, value, origin)
    return cast(MockConfig, config)  # every key of KEYS, each coerced to its kind


def parse_mock_url(url: str, scheme: str = "mock", allow_netloc: bool = False) -> tuple[str, MockConfig]:
    """Split ``mock://[netloc][?k=v&...]`` into (netloc, configuration)."""
    try:
        parts = urllib.parse.urlsplit(url)
        parts.port  # noqa: B018  (raises on a malformed host:port)
    except ValueError as exc:
        raise MockConfigError(f"{url!r} is not a valid {scheme}:// port string: {exc}") from None
    if parts.scheme.lower() != scheme:
        raise MockConfigError(f"{url!r} is not a {scheme}:// port string")
    if parts.netloc and not allow_netloc:
        raise MockConfigError(f"{scheme}:// takes no host part and no path: use {scheme}://?key=value&...")
    if parts.path not in ("", "/") or parts.fragment:
        raise MockConfigError(f"expected {scheme}://?key=value&... with no path")
    params: dict[str, str] = {}
    if parts.query:
        for item in parts.query.split("&"):
            if not item:
                continue
            key, sep, value = item.partition("=")
            key = urllib.parse.unquote_plus(key)
            if not sep or not key:
                raise MockConfigError(f"query item {item!r} is not key=value")
            if key in params:
                raise MockConfigError(f"key {key!r} given twice")
            params[key] = urllib.parse.unquote_plus(value)
    return parts.netloc, build_config(params, link="i2c" if scheme == "mock-i2c" else "serial")
