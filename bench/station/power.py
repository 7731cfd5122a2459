"""Power switches: what a station uses to power-cycle a board in its fixture.

A board that stopped answering (firmware hung, a brown-out that latched, a write cut short) is
brought back by switching its supply off and on; after a calibration write, a power cycle proves
the record survives it. The station needs only :class:`PowerSwitch`; which switch a fixture has is
named by a spec string (``--power SPEC``, ``power = "SPEC"`` in a station file's ``[[fixture]]``):

- ``mock``: the in-process simulated board behind a ``mock://`` or ``mock-i2c://`` port, switched directly;
- ``mock-control:HOST:PORT``: a simulator process (``compass-bench mock --pty/--tcp``) through its control
  endpoint (the ``control:`` line it prints; PROTOCOL.md §8, ``power off|on|cycle|state``);
- ``labgrid[:FILE]``: a labgrid power driver (bench.integrations.labgrid_driver, the ``labgrid`` extra);
- further schemes from plugins (bench.station.registry, docs/plugins.md) or :func:`register_scheme`.

Every wait is on the switch's clock (the board's, injectable), and every request to a switch has a
deadline: a switch that does not answer is a :class:`PowerError`, never a hang.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from bench.station.registry import Kind
from bench.station.schemes import Factory, SchemeRegistry, control_address, control_request, simulation_for_mock
from drivers import Clock, CompassBoard, CompassError, ExitCode, PortSpecError, SystemClock

DEFAULT_OFF_S = 1.0  # long enough for a real board's supply capacitors to drain and its MCU to see a clean reset
CONTROL_TIMEOUT_S = 5.0


class PowerError(CompassError):
    """The power switch failed or refused: the board's supply is in an unknown state."""

    exit_code = ExitCode.LINK


class PowerSpecError(PortSpecError):
    """The power switch spec is not one this tool knows (a user's mistake: exit code 2)."""


@runtime_checkable
class PowerSwitch(Protocol):
    """A board's supply, switched. ``name`` says which switch in messages and records."""

    name: str

    def on(self) -> None:
        """Switch the supply on (nothing when it is on)."""

    def off(self) -> None:
        """Switch the supply off."""

    def cycle(self, off_s: float = DEFAULT_OFF_S) -> None:
        """Off, ``off_s`` seconds on the switch's clock, on. The board then boots: waiting for it is the caller's."""


def cycle_by_off_on(switch: PowerSwitch, clock: Clock, off_s: float) -> None:
    """The usual ``cycle``: off, wait ``off_s`` on ``clock``, on."""
    if not off_s >= 0:
        raise ValueError(f"off time {off_s!r} s: must be 0 or more")
    switch.off()
    clock.sleep(off_s)
    switch.on()


class SimulationPowerSwitch:
    """The supply of an in-process simulated board (a ``mocks.SimulatedBoard``), switched directly."""

    def __init__(self, simulation: Any, clock: Clock | None = None, name: str = "mock") -> None:
        self.simulation = simulation
        self.clock: Clock = clock or simulation.clock
        self.name = name
        self.cycles = 0

    def on(self) -> None:
        self.simulation.power_on()

    def off(self) -> None:
        self.simulation.power_off()

    def cycle(self, off_s: float = DEFAULT_OFF_S) -> None:
        cycle_by_off_on(self, self.clock, off_s)
        self.cycles += 1


class ControlPowerSwitch:
    """The supply of a simulator process, through its control endpoint (``power off|on``, PROTOCOL.md §8).

    One TCP connection per request, each with a deadline: the endpoint may be restarted between them.
    """

    def __init__(self, host: str, port: int, *, clock: Clock | None = None,
                 timeout_s: float = CONTROL_TIMEOUT_S) -> None:
        self.host, self.port = host, port
        self.clock: Clock = clock or SystemClock()
        self.timeout_s = timeout_s
        self.name = f"mock-control:{host}:{port}"
        self.cycles = 0

    def request(self, line: str) -> dict[str, Any]:
        """Send one ``power ...`` line; the endpoint's JSON state. Raises PowerError on any failure."""
        answer = control_request(self.host, self.port, line, self.timeout_s, "power switch", PowerError)
        try:
            state = json.loads(answer)
        except ValueError:
            raise PowerError(f"power switch {self.host}:{self.port}: unexpected answer {'ok ' + answer!r} (not a "
                             f"simulator's control endpoint?)") from None
        return state if isinstance(state, dict) else {}

    def on(self) -> None:
        self.request("power on")

    def off(self) -> None:
        self.request("power off")

    def cycle(self, off_s: float = DEFAULT_OFF_S) -> None:
        cycle_by_off_on(self, self.clock, off_s)
        self.cycles += 1


SchemeFactory = Factory[PowerSwitch]
_REGISTRY: SchemeRegistry[PowerSwitch] = SchemeRegistry(Kind.POWER, "--power", "power switch", PowerSpecError)


def register_scheme(scheme: str, factory: SchemeFactory) -> None:
    """Let :func:`open_power_switch` open ``SCHEME:REST`` (or the bare ``SCHEME``) with ``factory``."""
    _REGISTRY.register(scheme, factory)


def open_mock_switch(rest: str, board: CompassBoard | None, clock: Clock | None) -> PowerSwitch:
    sim = simulation_for_mock("--power", rest, board, "switches the in-process simulated board", PowerSpecError)
    return SimulationPowerSwitch(sim, clock)


def open_control_switch(rest: str, board: CompassBoard | None, clock: Clock | None) -> PowerSwitch:
    host, port = control_address("--power", rest, PowerSpecError)
    return ControlPowerSwitch(host, port, clock=clock)


class SwitchingDriver(Protocol):
    """A driver that switches a supply: labgrid's ``PowerProtocol`` (ExternalPowerDriver, a PDU, a USB hub port)."""

    def on(self) -> None:
        """Supply on."""

    def off(self) -> None:
        """Supply off."""


class DriverPowerSwitch:
    """A supply switched by a driver with ``on()`` and ``off()``: a labgrid power driver (``PowerProtocol``:
    ExternalPowerDriver, a PDU, a USB hub port). ``cycle`` is off, a wait on the station's clock, on."""

    def __init__(self, driver: SwitchingDriver, clock: Clock, name: str) -> None:
        self.driver = driver
        self.clock = clock
        self.name = name
        self.cycles = 0

    def _switch(self, what: str, action: Callable[[], None]) -> None:
        try:
            action()
        except Exception as exc:  # a labgrid driver raises what its backend raises (ExecutionError, OSError, ...)
            text = " ".join(str(getattr(exc, "msg", None) or exc).split())
            raise PowerError(f"power switch {self.name}: {what} failed: {type(exc).__name__}: {text}") from None

    def on(self) -> None:
        self._switch("on", self.driver.on)

    def off(self) -> None:
        self._switch("off", self.driver.off)

    def cycle(self, off_s: float = DEFAULT_OFF_S) -> None:
        cycle_by_off_on(self, self.clock, off_s)
        self.cycles += 1


def check_spec(spec: str) -> None:
    """Raise PowerSpecError unless ``spec`` names a known kind of switch (nothing is opened or switched)."""
    _REGISTRY.scheme(spec)


def open_power_switch(spec: str, board: CompassBoard | None = None, clock: Clock | None = None) -> PowerSwitch:
    """The power switch ``spec`` names, for the board in that fixture.

    Raises:
        PowerSpecError: an unknown scheme or a malformed spec (names what would be right).
    """
    return _REGISTRY.open(spec, board, clock)
