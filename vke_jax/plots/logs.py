"""The figure of estimates on a log: each estimate over time with its +-2 sigma band."""

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from .._constants import ESTIMATE_NAMES, UNITS


def plot_estimate(
    columns: Sequence[str], table: np.ndarray, title: str = "estimates from the log"
) -> Figure:
    """Estimates with +-2 sigma bands: vx, vy, r, the forces, and lambda if present.

    Args:
        columns: names of the table's columns (`workflows.logs.output_columns`): t, each
            estimate and its `<name>_std`.
        table: (T, len(columns)) the estimates (SI units; NaN where none), e.g.
            `LogRun.kept` or `LogEstimate.table`.
        title: the figure title ("(+-2 sigma)" is appended).

    Returns:
        The matplotlib Figure, one panel per estimate over time [s] (the caller saves and
        closes it).
    """
    columns = list(columns)
    names = [n for n in (*ESTIMATE_NAMES, "lam") if n in columns]
    t = table[:, columns.index("t")]
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 1.8 * len(names)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names, strict=True):
        y = table[:, columns.index(name)]
        s = table[:, columns.index(f"{name}_std")]
        ax.plot(t, y, color="tab:blue", lw=1)
        ax.fill_between(t, y - 2 * s, y + 2 * s, color="tab:blue", alpha=0.2, lw=0)
        ax.set_ylabel(f"{name} [{UNITS.get(name, '-')}]")
        ax.grid(alpha=0.3)
        finite = y[np.isfinite(y)]
        if finite.size:
            # Limits from the estimate, not the band: a +-2 sigma band of the 1e6 prior's
            # first samples would flatten the curve.
            lo, hi = float(finite.min()), float(finite.max())
            pad = 0.3 * (hi - lo) + 1e-3 * max(abs(lo), abs(hi), 1.0)
            ax.set_ylim(lo - pad, hi + pad)
    axes[0].set_title(title + " (+-2 sigma)")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


__all__ = ["plot_estimate"]
