"""Run-time control of a simulated board, apart from the board protocol.

One small line protocol serves both the in-process API and the TCP control endpoint
of `compass-bench mock --pty/--tcp` (documented in PROTOCOL.md §8). Each request is
one line; each answer is one line starting with ``ok`` or ``error``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable

from .config import RUNTIME_KEYS, MockConfigError, did_you_mean
from .firmware import SimulatedBoard

FIELD_LIMIT_A_PER_M = 1e5  # far past the KMZ52's range (it saturates at a few kA/m): the ADC clips long before

HELP = ("commands: ping | get KEY | set KEY VALUE | field X Y Z | field none | describe | truth | stats | "
        "power off|on|cycle|state | "
        "grbl power-cycle | grbl latency MS | grbl hold | grbl resume | grbl door open|close | grbl state | help; "
        f"keys: {', '.join(RUNTIME_KEYS + ('sensitivity_scale',))}")


def _json(value: object) -> str:
    return json.dumps(value, separators=(",", ":"), allow_nan=False, default=float)


def truth(board: SimulatedBoard) -> dict:
    """What the board is exposed to right now, for tests that hold readings against it."""
    return {
        "field_at_board_a_per_m": [float(v) for v in board.sensor.field_at_board()],
        "field_along_sensors_a_per_m": list(board.true_field_at_sensors()),
        "temperature_c": board.env.temperature_c,
        "heading_deg": board.env.heading_deg,
        "pitch_deg": board.env.pitch_deg,
        "roll_deg": board.env.roll_deg,
        "magnetisation": [int(v) for v in board.sensor.magnetisation[: board.params.n_axes]],
        "boot_counter": board.boot_counter,
    }


Handler = Callable[[SimulatedBoard, list[str]], str]
COMMANDS: dict[str, Handler] = {}  # the registry: another module adds a command with @command("name")


def command(name: str) -> Callable[[Handler], Handler]:
    """Register a control command: the handler gets the board and the words after the command's name."""
    def register(handler: Handler) -> Handler:
        COMMANDS[name] = handler
        return handler
    return register


@command("ping")
def _ping(board: SimulatedBoard, args: list[str]) -> str:
    return "ok pong" if not args else _usage("ping")


@command("help")
def _help(board: SimulatedBoard, args: list[str]) -> str:
    return "ok " + HELP


@command("get")
def _get(board: SimulatedBoard, args: list[str]) -> str:
    if len(args) != 1:
        return _usage("get KEY")
    key = args[0]
    if key == "sensitivity_scale":
        return f"ok {board.env.sensitivity_scale!r}"
    if key not in RUNTIME_KEYS:
        return f"error unknown key {key!r}{did_you_mean(key, RUNTIME_KEYS + ('sensitivity_scale',))}; {HELP}"
    return f"ok {getattr(board.env, key)!r}"


@command("set")
def _set(board: SimulatedBoard, args: list[str]) -> str:
    if len(args) != 2:
        return _usage("set KEY VALUE")
    try:
        value = float(args[1])
    except ValueError:
        return f"error {args[1]!r} is not a number"
    if not math.isfinite(value):
        return f"error {args[1]!r} is not a finite number"
    board.set_runtime(args[0], value)
    return "ok"


@command("field")
def _field(board: SimulatedBoard, args: list[str]) -> str:
    if args == ["none"]:
        board.set_field_override(None)
        return "ok"
    if len(args) != 3:
        return "error field takes three numbers (A/m, board frame) or 'none'"
    try:
        x, y, z = (float(a) for a in args)
    except ValueError:
        return "error field takes three numbers (A/m, board frame) or 'none'"
    if not all(math.isfinite(v) and abs(v) <= FIELD_LIMIT_A_PER_M for v in (x, y, z)):
        return (f"error field {' '.join(args)}: each component must be a finite number within "
                f"+-{FIELD_LIMIT_A_PER_M:g} A/m")
    board.set_field_override((x, y, z))
    return "ok"


@command("grbl")
def _grbl(board: SimulatedBoard, args: list[str]) -> str:
    if board.grbl is None:
        return "error no simulated GRBL here: start the simulator with mock --pty --grbl"
    from .grbl import control as grbl_control
    return str(grbl_control(board.grbl, args))


@command("power")
def _power(board: SimulatedBoard, args: list[str]) -> str:
    """The board's supply, as a power switch in the fixture would switch it (a hung board needs off, then on)."""
    if len(args) != 1 or args[0] not in ("off", "on", "cycle", "state"):
        return _usage("power off|on|cycle|state")
    if args[0] == "off":
        board.power_off()
    elif args[0] == "on":
        board.power_on()
    elif args[0] == "cycle":
        board.power_off()
        board.power_on()
    return "ok " + _json({"powered": board.powered, "hung": board.hung, "boot_counter": board.boot_counter})


@command("describe")
def _describe(board: SimulatedBoard, args: list[str]) -> str:
    return "ok " + _json(board.params.as_dict()) if not args else _usage("describe")


@command("truth")
def _truth(board: SimulatedBoard, args: list[str]) -> str:
    return "ok " + _json(truth(board)) if not args else _usage("truth")


@command("stats")
def _stats(board: SimulatedBoard, args: list[str]) -> str:
    if args:
        return _usage("stats")
    return "ok " + _json({"board_work_s": board.work_s_total, "turntable_motion_s": board.turntable_motion_s()})


def _usage(form: str) -> str:
    return f"error usage: {form}; {HELP}"


def execute(board: SimulatedBoard, line: str) -> str:
    """Answer one control line: ``ok ...`` or ``error ...``, never an exception for a client's mistake."""
    words = line.split()
    if not words:
        return "error empty command; " + HELP
    handler = COMMANDS.get(words[0].lower())
    if handler is None:
        return f"error cannot parse {line.strip()!r}{did_you_mean(words[0].lower(), list(COMMANDS))}; {HELP}"
    try:
        return handler(board, words[1:])
    except MockConfigError as exc:
        return f"error {exc}"
