"""Line plots of training curves (matplotlib Figure objects, headless; no file IO)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def curves_figure(
    series: Mapping[str, tuple[np.ndarray, np.ndarray]], ylabel: str, title: str,
    xlabel: str = "step",
):
    """One line per name: series[name] = (x, y). Returns a matplotlib Figure."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4), constrained_layout=True)
    ax = fig.add_subplot()
    for name, (x, y) in series.items():
        ax.plot(np.asarray(x), np.asarray(y), label=name, linewidth=1.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if series:
        ax.legend(fontsize=7)
    return fig
