"""Figures of gradient tuning: the loss and parameter paths, friction curves, lambda.

Each function returns a `matplotlib.figure.Figure` (built without pyplot, so no backend is
chosen and nothing stays registered); the caller saves it, e.g. `fig.savefig(path, dpi=100)`.
"""

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from ..evaluation.metrics import normalised_friction_curve


def plot_history(history: Mapping[str, np.ndarray], trainables: Sequence) -> Figure:
    """The loss curve and the tuned parameters' paths of a fit, one panel each.

    Args:
        history: `FitResult.history`: "loss" (K,) and per trainable name its (K, ...)
            constrained values.
        trainables: the fit's `Trainable`s (a "diag_exp" one is drawn by its diagonal).

    Returns:
        The figure (1 + len(trainables) panels, log scale; linear for a parameter that
        is not positive throughout).
    """
    fig = Figure(figsize=(7, 2.4 * (1 + len(trainables))))
    axes = np.atleast_1d(fig.subplots(1 + len(trainables), 1))
    # Shifted above 0 for the log scale (an NLL can be negative).
    axes[0].semilogy(history["loss"] - min(0.0, np.min(history["loss"])) + 1e-12)
    axes[0].set_ylabel("loss")
    for ax, t in zip(axes[1:], trainables, strict=True):
        values = np.asarray(history[t.name])
        values = values.reshape(len(values), -1)
        if t.transform == "diag_exp":
            n = int(np.sqrt(values.shape[1]))
            values = values[:, :: n + 1]
        # A log axis draws nothing of a negative leaf (an ISO-W PKY1, say): linear there.
        (ax.semilogy if np.all(values > 0) else ax.plot)(values)
        ax.set_ylabel(t.name)
    axes[-1].set_xlabel("step")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_friction_curves(tires: Mapping[str, object], s_max: float = 0.3) -> Figure:
    """Normalised Burckhardt curves mu(s) / max(mu) on [0, s_max], one line per label.

    Args:
        tires: {label: BurckhardtParams}. s_max: largest resultant slip [-].

    Returns:
        The figure.
    """
    s = np.linspace(0.0, s_max, 301)
    fig = Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    for label, tire in tires.items():
        ax.plot(s, np.asarray(normalised_friction_curve(s, tire)), label=label)
    ax.set_xlabel("resultant slip s [-]")
    ax.set_ylabel("mu(s) / max mu")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def plot_lambda(ts, lam_true, estimates: Mapping[str, object]) -> Figure:
    """Lambda estimates against the true friction scale over time.

    Args:
        ts: (T,) sample times [s]. lam_true: (T,) true friction scale [-].
        estimates: {label: (T,) lambda estimate [-]}.

    Returns:
        The figure.
    """
    fig = Figure(figsize=(7, 3.5))
    ax = fig.subplots()
    ax.plot(np.asarray(ts), np.asarray(lam_true), "k", lw=2, label="true")
    for label, lam in estimates.items():
        ax.plot(np.asarray(ts), np.asarray(lam), label=label)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("lambda [-]")
    ax.set_ylim(0.0, 1.6)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig
