"""The live capture (``capture --live``): the readings as they arrive on the x-y, x-z and y-z
projections and on the sphere, the coverage cells filling, the running fit and its gates; a capture
turned by hand stops by itself once every gate passes."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bench.algorithms.fit import SPHERE_BANDS, SPHERE_SECTORS, FitRefused, FitResult, fit_sphere, sphere_cells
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


class LiveCapture:
    """One capture watched in the browser: its progress hook publishes, fits and stops it."""

    def __init__(self, title: str, fit: Callable[[Capture], FitResult], *, stop_when_passed: bool = True,
                 min_points: int = 12) -> None:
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
        self._publish()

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
                "stopped": self._stop_reason}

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
