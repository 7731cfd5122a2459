"""Run-time control of a simulated board, apart from the board protocol.

One small line protocol serves both the in-process API and the TCP control endpoint
of `compass-bench mock --pty/--tcp` (documented in PROTOCOL.md §8). Each request is
one line; each answer is one line starting with ``ok`` or ``error``.
"""

from __future__ import annotations

import json
import math

from .config import RUNTIME_KEYS, MockConfigError
from .firmware import SimulatedBoard

FIELD_LIMIT_A_PER_M = 1e5  # far past the KMZ52's range (it saturates at a few kA/m): the ADC clips long before

HELP = ("commands: ping | get KEY | set KEY VALUE | field X Y Z | field none | describe | truth | stats | "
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


def execute(board: SimulatedBoard, line: str) -> str:
    words = line.split()
    if not words:
        return "error empty command; " + HELP
    command, args = words[0].lower(), words[1:]
    try:
        if command == "ping" and not args:
            return "ok pong"
        if command == "help":
            return "ok " + HELP
        if command == "get" and len(args) == 1:
            key = args[0]
            if key == "sensitivity_scale":
                return f"ok {board.env.sensitivity_scale!r}"
            if key not in RUNTIME_KEYS:
                return f"error unknown key {key!r}; {HELP}"
            return f"ok {getattr(board.env, key)!r}"
        if command == "set" and len(args) == 2:
            try:
                value = float(args[1])
            except ValueError:
                return f"error {args[1]!r} is not a number"
            if not math.isfinite(value):
                return f"error {args[1]!r} is not a finite number"
            board.set_runtime(args[0], value)
            return "ok"
        if command == "field" and args == ["none"]:
            board.set_field_override(None)
            return "ok"
        if command == "field" and len(args) == 3:
            try:
                vector = tuple(float(a) for a in args)
            except ValueError:
                return "error field takes three numbers (A/m, board frame) or 'none'"
            if not all(math.isfinite(v) and abs(v) <= FIELD_LIMIT_A_PER_M for v in vector):
                return (f"error field {' '.join(args)}: each component must be a finite number within "
                        f"+-{FIELD_LIMIT_A_PER_M:g} A/m")
            board.set_field_override(vector)  # type: ignore[arg-type]
            return "ok"
        if command == "grbl":
            grbl = getattr(board, "grbl", None)
            if grbl is None:
                return "error no simulated GRBL here: start the simulator with mock --pty --grbl"
            from .grbl import control as grbl_control
            return grbl_control(grbl, args)
        if command == "describe" and not args:
            return "ok " + _json(board.params.as_dict())
        if command == "truth" and not args:
            return "ok " + _json(truth(board))
        if command == "stats" and not args:
            return "ok " + _json({"board_work_s": board.work_s_total,
                                  "turntable_motion_s": board.turntable_motion_s()})
    except MockConfigError as exc:
        return f"error {exc}"
    return f"error cannot parse {line.strip()!r}; {HELP}"
