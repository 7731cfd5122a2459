"""The one registry of "name or URL scheme -> implementation": ports, stages, power switches, chambers.

Every spec the tool takes (``--port``, ``--stage``, ``--power``, ``--chamber``, a station file's
``[[fixture]]``) is ``SCHEME[:REST]``; its kind's table names the function that opens it. The
built-in schemes are listed below as ``module:function`` and imported only when one is opened (the
simulator, labgrid and GRBL load only when asked for); docs/plugins.md lists them all.

Other packages add schemes as python-can's backends do, through the entry-point group
``compass_bench.plugins``: an entry named ``KIND.SCHEME`` (``port.``, ``stage.``, ``power.``,
``chamber.``) whose value is the opening function, e.g. in a plugin's pyproject.toml::

    [project.entry-points."compass_bench.plugins"]
    "power.mypdu" = "mypdu.compass:open_switch"

A built-in scheme wins over a plugin of the same name. :func:`register` adds one from code. What an
opening function is called with, by kind:

- ``port``: ``(port, **kwargs) -> drivers.CompassBoard`` (the whole port string; kwargs of drivers.open_board);
  a port whose scheme no entry names is a serial port or pyserial URL (the ``serial`` entry);
- ``stage``: ``(rest, board, **options) -> drivers.stage.Stage`` (options: axis, clock, settle_s, ...);
- ``power``: ``(rest, board, clock) -> bench.station.power.PowerSwitch``;
- ``chamber``: ``(rest, board, clock) -> bench.station.chamber.Chamber``.
"""

from __future__ import annotations

import enum
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

GROUP = "compass_bench.plugins"
OWN_PACKAGES = ("bench", "drivers", "firmware_protocol", "mocks")


class Kind(enum.Enum):
    """What a spec names."""

    PORT = "port"
    STAGE = "stage"
    POWER = "power"
    CHAMBER = "chamber"


@dataclass(frozen=True)
class Scheme:
    """One scheme of one kind: how it is written, what it is, and the function that opens it.

    ``target`` is ``module:function`` (imported when the scheme is first opened) or the function itself;
    ``extra`` the pip extra that brings what it needs (named when that is not installed); ``listed``
    False keeps it out of the "expected one of" line of an unknown spec (it still opens).
    """

    kind: Kind
    name: str
    form: str
    summary: str
    target: str | Callable[..., Any]
    extra: str = ""
    listed: bool = True
    origin: str = "built in"


class MissingExtra(Exception):
    """A scheme's implementation needs an optional package that is not installed (the message says which)."""


_S, _P, _W, _C = Kind.STAGE, Kind.PORT, Kind.POWER, Kind.CHAMBER
BUILT_IN: tuple[Scheme, ...] = (
    Scheme(_P, "serial", "DEVICE or any pyserial URL", "a serial port (/dev/ttyUSB0, COM3) or a pyserial URL "
           "(socket://, rfc2217://, loop://): the default for a port whose scheme no other entry names",
           "bench.station.ports:open_serial"),
    Scheme(_P, "mock", "mock://[?OPTIONS]", "the in-process simulated board on a serial line",
           "bench.station.ports:open_mock"),
    Scheme(_P, "mock-i2c", "mock-i2c://[?OPTIONS]", "the in-process simulated board on an I2C bus",
           "bench.station.ports:open_mock_i2c"),
    Scheme(_P, "i2c", "i2c:BUS[:ADDR]", "a board on a Linux I2C bus (smbus2)", "bench.station.ports:open_serial"),
    Scheme(_P, "i2c-tcp", "i2c-tcp:HOST:PORT[:ADDR]", "an I2C bus reached over TCP (a simulator process, a bridge)",
           "bench.station.ports:open_serial"),
    Scheme(_P, "labgrid", "labgrid:FILE", "the board of a labgrid environment's target main",
           "bench.integrations.labgrid_driver:open_labgrid_port", extra="labgrid"),
    Scheme(_S, "mock", "mock", "turns the in-process simulated board (heading, pitch and roll)",
           "bench.station.stages:open_mock_stage"),
    Scheme(_S, "manual", "manual", "the operator turns the fixture when prompted", "bench.station.stages:open_manual"),
    Scheme(_S, "grbl", "grbl:PORT", "a GRBL 1.1 turntable controller (the axis from --stage-axis)",
           "bench.station.stages:open_grbl"),
    Scheme(_S, "labgrid", "labgrid", "the GRBL turntable of the labgrid target the board was opened through",
           "bench.integrations.labgrid_driver:open_labgrid_stage", extra="labgrid", listed=False),
    Scheme(_W, "mock", "mock", "switches the in-process simulated board", "bench.station.power:open_mock_switch"),
    Scheme(_W, "mock-control", "mock-control:HOST:PORT", "a simulator process's control endpoint (PROTOCOL.md §8)",
           "bench.station.power:open_control_switch"),
    Scheme(_W, "labgrid", "labgrid[:FILE]", "a labgrid power driver (the board's target's, or FILE's target main)",
           "bench.integrations.labgrid_driver:open_labgrid_switch", extra="labgrid"),
    Scheme(_C, "mock", "mock", "sets the in-process simulated board's temperature",
           "bench.station.chamber:open_mock_chamber"),
    Scheme(_C, "mock-control", "mock-control:HOST:PORT", "a simulator process's temperature (PROTOCOL.md §8)",
           "bench.station.chamber:open_control_chamber"),
)
_registered: dict[tuple[Kind, str], Scheme] = {}


def register(kind: Kind, name: str, target: str | Callable[..., Any], *, form: str = "", summary: str = "") -> None:
    """Add (or replace) a scheme from code; ``target`` is the opening function or ``module:function``."""
    _registered[(kind, name)] = Scheme(kind, name, form or f"{name}:...", summary, target, origin="registered")


def unregister(kind: Kind, name: str) -> None:
    """Take back what :func:`register` added (a test's clean-up)."""
    _registered.pop((kind, name), None)


def _plugins(kind: Kind) -> dict[str, Scheme]:
    from importlib import metadata  # read only when a name is not built in (start-up stays light)
    out: dict[str, Scheme] = {}
    for entry in metadata.entry_points(group=GROUP):
        prefix, _, name = entry.name.partition(".")
        if prefix == kind.value and name:
            origin = entry.dist.name if entry.dist is not None else "a plugin"
            out[name] = Scheme(kind, name, f"{name}:...", f"from {origin}", entry.value, origin=origin)
    return out


def schemes(kind: Kind) -> dict[str, Scheme]:
    """Every scheme of ``kind`` by name: the built-ins, then those registered from code, then plugins."""
    out = {s.name: s for s in BUILT_IN if s.kind is kind}
    for name, s in [*((n, s) for (k, n), s in _registered.items() if k is kind), *_plugins(kind).items()]:
        out.setdefault(name, s)
    return out


def find(kind: Kind, name: str) -> Scheme | None:
    """The scheme ``name`` of ``kind``, or None."""
    for s in BUILT_IN:
        if s.kind is kind and s.name == name:
            return s
    return _registered.get((kind, name)) or _plugins(kind).get(name)


def load(scheme: Scheme) -> Callable[..., Any]:
    """The scheme's opening function, imported now.

    Raises:
        MissingExtra: it needs an optional package that is not installed (says what to install).
    """
    if callable(scheme.target):
        return scheme.target
    module_name, _, attr = scheme.target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing in OWN_PACKAGES or not missing:
            raise
        hint = (f"pip install 'kmz-compass-bench[{scheme.extra}]'" if scheme.extra
                else f"install {scheme.origin}'s dependencies")
        raise MissingExtra(f"{scheme.extra or missing} is not installed here: {hint}") from None
    function: Callable[..., Any] = getattr(module, attr)
    return function


def split(spec: str) -> tuple[str, str]:
    """(scheme, rest) of ``SCHEME[:REST]``."""
    scheme, _, rest = spec.partition(":")
    return scheme, rest
