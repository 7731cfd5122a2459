"""The live capture (``capture --live``): the readings as they arrive on the x-y, x-z and y-z
projections and on the sphere, the coverage cells filling, the running fit and its gates; a capture
turned by hand stops by itself once every gate passes."""

from __future__ import annotations

import dataclasses
import hmac
import math
import secrets
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bench.algorithms.fit import (
    DEFAULT_LIMITS,
    SPHERE_BANDS,
    SPHERE_SECTORS,
    FitLimits,
    FitRefused,
    FitResult,
    fit_sphere,
    sphere_cells,
)
from bench.procedures.capture import Capture
from bench.web.server import ChangeFeed

CIRCLE_SECTORS = 24  # the 2-D coverage cells: 15 deg sectors of the turn, as `capture` reports them


class LiveStop(Exception):
    """Raised from the capture's progress to end it early: the gates passed, or the page asked."""


def coverage_cells(m: np.ndarray, centre: np.ndarray) -> tuple[list[int], int]:
    """The coverage cells holding a reading (directions from ``centre``): 32 equal-area cells of the
    sphere for 3-D readings (the fit's own cells), 24 sectors of the circle for 2-D; and how many there are."""
    d = np.asarray(m, dtype=float) - centre
    if d.shape[0] == 0:
        return [], SPHERE_BANDS * SPHERE_SECTORS if d.shape[1] == 3 else CIRCLE_SECTORS
    if d.shape[1] == 3:
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        cells = sphere_cells(d / np.where(norm > 0, norm, 1.0))
        return sorted({int(c) for c in cells}), SPHERE_BANDS * SPHERE_SECTORS
    angles = np.mod(np.degrees(np.arctan2(d[:, 1], d[:, 0])), 360.0)
    return sorted({int(a // (360 / CIRCLE_SECTORS)) % CIRCLE_SECTORS for a in angles}), CIRCLE_SECTORS


def _gates(gates: Any) -> list[dict[str, Any]]:
    return [{"name": g.name, "value": g.value, "threshold": g.threshold, "rule": g.rule, "passed": g.passed,
             "cause": g.cause} for g in gates]


class WriteRefused(Exception):
    """The page's write to the board cannot be done (no passing fit, a wrong code, written already)."""


def moved_gates(limits: FitLimits) -> list[dict[str, Any]]:
    """The fit's gates the user moved from their defaults (FitLimits): each with both values."""
    return [{"name": f.name, "value": getattr(limits, f.name), "default": getattr(DEFAULT_LIMITS, f.name)}
            for f in dataclasses.fields(FitLimits) if getattr(limits, f.name) != getattr(DEFAULT_LIMITS, f.name)]


class LiveCapture:
    """One capture watched in the browser: its progress hook publishes, fits and stops it; once it is done
    and every gate passed, the page may write the calibration into the board (:meth:`offer_write`)."""

    def __init__(self, title: str, fit: Callable[[Capture], FitResult], *, stop_when_passed: bool = True,
                 min_points: int = 12, limits: FitLimits = DEFAULT_LIMITS) -> None:
        self.title = title
        self.fit = fit
        self.stop_when_passed = stop_when_passed
        self.min_points = min_points
        self.capture = Capture()
        self.feed = ChangeFeed()
        self.viewer = threading.Event()
        self._stop_reason = ""
        self._last_fit_n = 0
        self.total = 0
        self.state = "waiting"  # waiting (for a page), capturing, done
        self.result: dict[str, Any] = {"model": "", "refused": "", "gates": []}
        self.fit_centre: np.ndarray | None = None
        self.fit_strength: float | None = None
        self.limits = limits
        self._writer: Callable[[], str] | None = None
        self._write_code = ""
        self._write_lock = threading.Lock()
        self.write_state = {"offered": False, "done": False, "message": "", "board": "",
                            "moved_gates": moved_gates(limits)}
        self._publish()

    # --- writing the passing fit into the board (the page's action) -----------------------------------
    def offer_write(self, board_serial: str, writer: Callable[[], str]) -> str:
        """Let the page write this capture's calibration into the board (``writer`` makes the same checks as
        `cal write`, writes and reads back); only after every gate passed. Returns the one-time code the
        terminal shows and the page must send: someone at the station, not any page that can reach it."""
        if not self.result.get("passed"):
            raise WriteRefused("the fit did not pass every gate: nothing to write")
        self._writer = writer
        self._write_code = f"{secrets.randbelow(10**4):04d}-{secrets.randbelow(10**4):04d}"
        self.write_state.update(offered=True, board=board_serial)
        self._publish()
        return self._write_code

    def write(self, code: str) -> str:
        """The page's 'write to board': the code checked, the calibration written once; the result's text."""
        with self._write_lock:
            if self._writer is None:
                raise WriteRefused("writing is not offered: the capture is not done, or a gate did not pass")
            if self.write_state["done"]:
                raise WriteRefused(f"written already: {self.write_state['message']}")
            if not hmac.compare_digest(str(code).strip().encode(), self._write_code.encode()):
                raise WriteRefused("that is not the code this capture printed on the terminal: nothing was written")
            try:
                message = self._writer()
            except Exception as exc:  # the board refused it, or its link failed: said on the page, as cal write says
                self.write_state.update(message=f"not written: {exc}")
                self._publish()
                raise WriteRefused(f"not written: {exc}") from None
            self.write_state.update(done=True, message=message)
            self._publish()
            return message

    # --- the page side ---------------------------------------------------------------------------
    def viewer_connected(self) -> None:
        self.viewer.set()

    def stop(self, reason: str) -> None:
        """End the capture at the next reading (what was read is kept)."""
        if not self._stop_reason:
            self._stop_reason = reason

    def wait_for_viewer(self, timeout_s: float | None = None) -> bool:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.viewer.wait(0.2):
            if deadline is not None and time.monotonic() > deadline:
                return False
        return True

    # --- the capture side ------------------------------------------------------------------------
    def progress(self, done: int, total: int, note: str = "") -> None:
        """The capture's progress hook: publish, fit now and then, and stop once the gates pass."""
        self.state, self.total = "capturing", total
        n = len(self.capture)
        if n >= self.min_points and (n - self._last_fit_n >= max(1, n // 20) or done >= total):
            self._run_fit()
        self._publish(note)
        if self.stop_when_passed and self.result.get("passed"):
            self.stop(f"every gate passed after {n} readings")
        if self._stop_reason and done < total:
            raise LiveStop(self._stop_reason)

    def _run_fit(self) -> None:
        self._last_fit_n = len(self.capture)
        try:
            fit = self.fit(self.capture)
        except FitRefused as exc:
            self.result = {"model": "", "refused": str(exc), "gates": _gates(exc.gates), "passed": False}
            return
        except (ValueError, np.linalg.LinAlgError) as exc:
            self.result = {"model": "", "refused": str(exc), "gates": [], "passed": False}
            return
        self.fit_centre, self.fit_strength = np.array(fit.offset), fit.field_strength
        self.result = {"model": fit.model.name, "refused": "", "gates": _gates(fit.gates), "passed": True,
                       "field_strength": fit.field_strength, "offset": list(fit.offset),
                       "matrix": [list(r) for r in fit.matrix], "residual_rms": fit.residual_rms,
                       "coverage": fit.coverage, "n_points": fit.n_points, "n_excluded": fit.n_excluded}

    def finish(self, summary: dict[str, Any] | None = None) -> None:
        """The capture ended (the CLI's own fit and files follow in ``summary``)."""
        if len(self.capture) >= self.min_points and self._last_fit_n != len(self.capture):
            self._run_fit()
        self.state = "done"
        self._publish(summary=summary or {})

    def snapshot(self) -> dict[str, Any]:
        m = self.capture.field_array() if len(self.capture) else np.zeros((0, 2))
        centre, radius = self._centre(m)
        cells, cell_count = coverage_cells(m, centre)
        return {"title": self.title, "state": self.state, "done": len(self.capture), "total": self.total,
                "dims": int(m.shape[1]), "points": np.round(m, 4).tolist(), "centre": [float(c) for c in centre],
                "radius": radius, "cells": cells, "cell_count": cell_count, "fit": self.result,
                "stopped": self._stop_reason, "write": dict(self.write_state)}

    def _centre(self, m: np.ndarray) -> tuple[np.ndarray, float | None]:
        """The centre the page draws and counts cells about: the running fit's, else a plain sphere (or circle)
        through the readings (unbiased by a capture that covers one side only), else their mean."""
        if self.fit_centre is not None and len(self.fit_centre) == m.shape[1]:
            return self.fit_centre, self.fit_strength
        if len(m) >= m.shape[1] + 2:
            try:
                with np.errstate(all="ignore"):
                    centre, radius = fit_sphere(m)
            except (ValueError, np.linalg.LinAlgError):  # readings on no sphere (all in one spot)
                centre, radius = np.full(m.shape[1], np.nan), math.nan
            if np.all(np.isfinite(centre)) and math.isfinite(radius) and radius > 0:
                return np.asarray(centre, dtype=float), float(radius)
        return (m.mean(axis=0), None) if len(m) else (np.zeros(m.shape[1]), None)

    def _publish(self, note: str = "", summary: dict[str, Any] | None = None) -> None:
        data = self.snapshot()
        data["note"] = note
        data["summary"] = summary or {}
        self.feed.put("capture", data)

    def run(self, capture_fn: Callable[[], Capture]) -> Capture:
        """``capture_fn()`` (which fills :attr:`capture`); what it read is kept when it is stopped early."""
        try:
            return capture_fn()
        except LiveStop:
            return self.capture


def finite(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None
