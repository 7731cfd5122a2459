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


def lissajous_png(path: str | Path, raw: np.ndarray, corrected: np.ndarray | None, *, strength: float | None = None,
                  title: str = "", unit: str = "A/m", flag: str = "--png") -> Path:
    """Vy against Vx over a rotation: raw and corrected side by side (AN00022 Figure 20).

    A perfect, interference-free board draws a circle centred on (0, 0) with the field's
    radius; hard iron shifts it, soft iron, ΔS and β deform it.
    """
    plt = _pyplot()
    panels = 2 if corrected is not None else 1
    fig, axes = plt.subplots(1, panels, figsize=(5.2 * panels, 5.0), squeeze=False)
    for ax, data, name in zip(axes[0], (raw, corrected), ("raw", "corrected")):
        if data is None:
            continue
        ax.plot(data[:, 0], data[:, 1], ".", ms=3, color="#1f5fa8" if name == "raw" else "#1a7f37")
        if name == "corrected" and strength:
            t = np.linspace(0, 2 * np.pi, 361)
            ax.plot(strength * np.cos(t), strength * np.sin(t), "-", lw=0.8, color="#888888", label="ideal circle")
            ax.legend(loc="upper right", fontsize=8)
        ax.axhline(0, color="#bbbbbb", lw=0.6)
        ax.axvline(0, color="#bbbbbb", lw=0.6)
        ax.plot([0], [0], "+", color="k")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"Vx ({unit})")
        ax.set_ylabel(f"Vy ({unit})")
        ax.set_title(f"{name}")
        ax.grid(True, lw=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    from .output import figure_png, write_atomic
    try:
        png = figure_png(fig, dpi=110)
    finally:
        plt.close(fig)
    path = Path(path)
    write_atomic(path, png, flag)  # atomic: a kill during rendering leaves the old picture or none
    return path
