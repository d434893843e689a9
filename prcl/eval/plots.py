"""Pictures: precision-recall curves and similarity matrices (matplotlib, extra ``plot``).

Figures are drawn with matplotlib's object API on the Agg canvas (no pyplot, no GUI, no
global backend switch) and written atomically as PNG.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import PrclError
from ..io import write_atomic


INSTALL_HINT = "pip install 'prcl[plot]'  (or: pip install matplotlib)"


class MissingDependency(PrclError, ImportError):
    """An optional package that a feature needs is not installed."""


def require_matplotlib():
    """Import matplotlib's Figure and Agg canvas, or raise MissingDependency with the fix."""
    try:
        from matplotlib.figure import Figure
        from matplotlib.backends.backend_agg import FigureCanvasAgg
    except ImportError as e:
        raise MissingDependency(f"drawing pictures needs matplotlib, which is not installed "
                                f"({e}); {INSTALL_HINT}") from None
    return Figure, FigureCanvasAgg


def _save(fig, path, canvas_cls, dpi=110):
    canvas_cls(fig)
    return write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=dpi))


def plot_pr_curves(curves: dict, path, title: str = "Precision-recall") -> Path:
    """curves: label -> (precision, recall) arrays (as prcl.metrics.pr_curve returns them);
    labels may carry the AP. Writes a PNG to path."""
    Figure, Canvas = require_matplotlib()
    fig = Figure(figsize=(5.5, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    for name, (P, R) in curves.items():
        ax.plot(np.asarray(R), np.asarray(P), marker=".", markersize=3, linewidth=1.5, label=name)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.0)
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.set_title(title)
    if curves:
        ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return _save(fig, path, Canvas)


def plot_matrices(matrices: dict, path, gt=None, title: str | None = None) -> Path:
    """matrices: label -> M x N array, drawn side by side (rows = database, columns =
    queries), each scaled to its own min..max; gt (boolean M x N) is added as a last panel."""
    Figure, Canvas = require_matplotlib()
    panels = list(matrices.items())
    if gt is not None:
        panels.append(("ground truth", np.asarray(gt, dtype=np.float32)))
    n = max(len(panels), 1)
    fig = Figure(figsize=(3.2 * n, 3.6))
    for k, (name, A) in enumerate(panels):
        ax = fig.add_subplot(1, n, k + 1)
        A = np.asarray(A, dtype=np.float32)
        ax.imshow(A, cmap="viridis" if name != "ground truth" else "gray_r",
                  aspect="auto", interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("query")
        if k == 0:
            ax.set_ylabel("database")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path, Canvas)


__all__ = ["MissingDependency", "require_matplotlib", "plot_pr_curves", "plot_matrices"]
