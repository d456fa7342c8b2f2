"""The figure of a log's signals as read: each signal in SI units on its own time base."""

from collections.abc import Mapping

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from ..io.channel_map import SIGNAL_UNITS


def plot_signals(
    signals: Mapping[str, tuple[np.ndarray, np.ndarray]], title: str = "signals as read"
) -> Figure:
    """One panel per signal: its samples (SI units) over time, as read from the file.

    Args:
        signals: {signal: (t (n,) [s], values (n,))}, e.g. `MappedLog.signals`.
        title: the figure title.

    Returns:
        The matplotlib Figure (the caller saves and closes it).
    """
    names = list(signals)
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 1.6 * len(names)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names, strict=True):
        t, v = signals[name]
        ax.plot(t, v, ".", ms=1.5, color="tab:blue")
        ax.set_ylabel(f"{name} [{SIGNAL_UNITS.get(name, '-')}]")
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


__all__ = ["plot_signals"]
