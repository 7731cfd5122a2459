"""Plots as files: the Lissajous test diagram (note Figure 20) and friends, through matplotlib's Agg.

matplotlib is imported here only, when a picture is asked for.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


PROJECTIONS = ((0, 1, "x", "y"), (0, 2, "x", "z"), (1, 2, "y", "z"))


def _panel(ax, data: np.ndarray, i: int, j: int, names: tuple[str, str], name: str, strength: float | None,
           unit: str) -> None:
    ax.plot(data[:, i], data[:, j], ".", ms=3, color="#1f5fa8" if name == "raw" else "#1a7f37", label="readings")
    if strength:
        t = np.linspace(0, 2 * np.pi, 361)
        ax.plot(strength * np.cos(t), strength * np.sin(t), "-", lw=0.8, color="#888888",
                label=f"ideal, r = {strength:.3g} {unit}")
    centre = data[:, [i, j]].mean(axis=0)
    ax.plot([centre[0]], [centre[1]], "x", color="#c00", ms=7, label=f"mean ({centre[0]:.2f}, {centre[1]:.2f})")
    ax.axhline(0, color="#bbbbbb", lw=0.6)
    ax.axvline(0, color="#bbbbbb", lw=0.6)
    ax.plot([0], [0], "+", color="k", ms=10)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"V{names[0]} ({unit})")
    ax.set_ylabel(f"V{names[1]} ({unit})")
    ax.set_title(f"{name}, {names[0]}-{names[1]}")
    ax.grid(True, lw=0.3)
    ax.legend(loc="upper right", fontsize=6)


def matrix_text(matrix, offset=None, unit: str = "A/m") -> str:
    """The fit's correction matrix M (corrected = R M (raw - offset)) and the soft iron it implies,
    M^-1 up to a rotation, as text for a figure."""
    m = np.asarray(matrix, dtype=float)
    rows = lambda a: "  ".join("[" + ", ".join(f"{v:+.4f}" for v in r) + "]" for r in a)  # noqa: E731
    text = f"correction matrix M: {rows(m)}"
    try:
        text += f"\nsoft iron, M^-1 (up to a rotation): {rows(np.linalg.inv(m))}"
    except np.linalg.LinAlgError:
        text += "\nM is singular: no soft-iron estimate"
    if offset is not None:
        text += "\nhard-iron offset: [" + ", ".join(f"{v:+.3f}" for v in offset) + f"] {unit}"
    return text


def lissajous_png(path: str | Path, raw: np.ndarray, corrected: np.ndarray | None, *, strength: float | None = None,
                  title: str = "", unit: str = "A/m", flag: str = "--png", matrix=None, offset=None) -> Path:
    """Vy against Vx over a rotation: raw and corrected side by side (AN00022 Figure 20); with a
    third axis (a 3-D tumble) the x-y, x-z and y-z projections of each, and the fit's matrix.

    A perfect, interference-free board draws a circle centred on (0, 0) with the field's
    radius (a sphere, seen in its projections, for a tumble); hard iron shifts it, soft iron,
    ΔS and β deform it. The ideal circle is drawn on the corrected panels.
    """
    plt = _pyplot()
    fig = lissajous_figure(plt, raw, corrected, strength=strength, title=title, unit=unit, matrix=matrix,
                           offset=offset)
    from bench.common.output import figure_png, write_atomic
    try:
        png = figure_png(fig, dpi=110)
    finally:
        plt.close(fig)
    path = Path(path)
    write_atomic(path, png, flag)  # atomic: a kill during rendering leaves the old picture or none
    return path


def lissajous_figure(plt, raw: np.ndarray, corrected: np.ndarray | None, *, strength: float | None = None,
                     title: str = "", unit: str = "A/m", matrix=None, offset=None):
    """The figure :func:`lissajous_png` writes."""
    three_d = raw.ndim == 2 and raw.shape[1] >= 3
    projections = PROJECTIONS if three_d else PROJECTIONS[:1]
    sets = [("raw", raw)] + ([("corrected", corrected)] if corrected is not None else [])
    if three_d:
        fig, axes = plt.subplots(len(sets), 3, figsize=(14.0, 4.6 * len(sets) + (0.9 if matrix is not None else 0)),
                                 squeeze=False)
        for row, (name, data) in enumerate(sets):
            for col, (i, j, a, b) in enumerate(projections):
                _panel(axes[row][col], data, i, j, (a, b), name, strength if name == "corrected" else None, unit)
    else:
        fig, axes = plt.subplots(1, len(sets), figsize=(5.2 * len(sets), 5.0 + (0.8 if matrix is not None else 0)),
                                 squeeze=False)
        for col, (name, data) in enumerate(sets):
            _panel(axes[0][col], data, 0, 1, ("x", "y"), name, strength if name == "corrected" else None, unit)
    if title:
        fig.suptitle(title)
    if matrix is not None:
        fig.text(0.01, 0.005, matrix_text(matrix, offset, unit), fontsize=8, family="monospace", va="bottom")
        fig.tight_layout(rect=(0, 0.09 if three_d else 0.12, 1, 1))
    else:
        fig.tight_layout()
    return fig
