"""Plot helpers shared by the session and progress reports (matplotlib, no pyplot state).

Figures are made with :class:`matplotlib.figure.Figure` directly, never ``pyplot``: no global
figure registry, no GUI backend, safe to call from any thread or a headless machine. A 1 kHz
session of 10 minutes has 600 000 samples a signal, far more than a figure has pixels; every
time series is drawn as its min/max envelope over at most :data:`ENVELOPE_BINS` bins, which
keeps peaks (a spike of one tick still shows) at a fixed cost.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

ENVELOPE_BINS = 1500
DPI = 100
# Colours a colour-blind reader can tell apart (Okabe-Ito).
MEASURED = "#0072B2"
DESIRED = "#D55E00"
REFERENCE = "#009E73"
HEALTHY = "#CC79A7"
SHADE_LABEL = "#E69F00"
SHADE_DETECTOR = "#56B4E9"
GREY = "#7f7f7f"

F64 = NDArray[np.float64]


def envelope(t: F64, y: F64, bins: int = ENVELOPE_BINS) -> tuple[F64, F64]:
    """(t, y) reduced to the min and max of each of ``bins`` equal bins (NaN-aware), in time order."""
    n = len(t)
    if n <= 2 * bins:
        return t, y
    edges = np.linspace(0, n, bins + 1).astype(np.int64)[:-1]
    with np.errstate(invalid="ignore"):
        lo = np.fmin.reduceat(y, edges)
        hi = np.fmax.reduceat(y, edges)
    tm = t[edges]
    return np.repeat(tm, 2), np.column_stack([lo, hi]).reshape(-1)


def spans(t: F64, on: NDArray[np.bool_]) -> list[tuple[float, float]]:
    """The [start, end] times of each run of True in ``on``."""
    if len(on) == 0 or not on.any():
        return []
    d = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends, strict=False)]


def shade(ax: Any, intervals: list[tuple[float, float]], colour: str, label: str | None = None) -> None:
    for i, (a, b) in enumerate(intervals):
        ax.axvspan(a, b, color=colour, alpha=0.25, lw=0, label=label if i == 0 else None)


def figure(
    rows: int = 1,
    cols: int = 1,
    height: float = 2.2,
    width: float = 10.0,
    left: float = 0.9,
    top: float = 0.4,
    bottom: float = 0.5,
    right: float = 0.25,
    **kw: Any,
) -> tuple[Figure, Any]:
    """A figure of ``rows`` × ``cols`` axes, ``height`` inches a row; margins in inches.

    Fixed margins, not matplotlib's constrained layout: that layout draws every figure once more
    to measure it, which was half of a report's build time."""
    h = height * rows
    fig = Figure(figsize=(width, h), dpi=DPI)
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    fig.subplots_adjust(
        left=left / width,
        right=1 - right / width,
        top=1 - top / h,
        bottom=bottom / h,
        hspace=0.25 if kw.get("sharex") else 0.45,
        wspace=0.22,
    )
    return fig, axes


def save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, format="png")
    return path


def no_data(ax: Any, what: str) -> None:
    ax.text(0.5, 0.5, what, ha="center", va="center", transform=ax.transAxes, color=GREY)
    ax.set_xticks([])
    ax.set_yticks([])


def colormap(name: str) -> Any:
    from matplotlib import colormaps

    return colormaps[name]
