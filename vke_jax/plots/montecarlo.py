"""Figures of a Monte-Carlo batch (`MonteCarloResult`): error envelopes, ANEES/ANIS with
their chi-square bounds, RMSE histograms, 3-sigma coverage per quantity. Each function
returns a matplotlib Figure."""

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from .._constants import ESTIMATE_NAMES, UNITS
from ..evaluation.consistency import COVERAGE_NAMES, chi2_bounds

# The quantities the envelopes and histograms show.
QUANTITIES = ("vx", "vy", "r")


def envelope_figure(result) -> Figure:
    """Errors of vx, vy, r over time per estimator: the kept runs' errors and the mean
    +- 2 std envelope over all good runs.

    Args:
        result: a `MonteCarloResult` (its `kept` runs are drawn when present).
    """
    ts, names = result.ts, result.names
    fig, axes = plt.subplots(3, len(names), figsize=(4.5 * len(names), 8), squeeze=False,
                             sharex=True)  # fmt: skip
    for col, name in enumerate(names):
        step = result.per_step[name]
        for row, q in enumerate(QUANTITIES):
            ax = axes[row, col]
            j = ESTIMATE_NAMES.index(q)
            if result.kept is not None:
                err = result.kept.runs[name].estimate[..., j] - result.kept.truth[..., j]
                ax.plot(ts, err.T, lw=0.5, alpha=0.6)
            mean, std = step.err_mean[:, j], step.err_std[:, j]
            ax.fill_between(ts, mean - 2 * std, mean + 2 * std, color="k", alpha=0.15,
                            label="mean ± 2 std (all runs)")  # fmt: skip
            ax.plot(ts, mean, "k", lw=1)
            ax.set_ylabel(f"{q} error [{UNITS[q]}]")
            ax.set_title(name if row == 0 else "")
            if row == 2:
                ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize="small")
    fig.tight_layout()
    return fig


def consistency_figure(result, probability: float = 0.95) -> Figure:
    """ANEES and ANIS over time with their two-sided chi-square bounds, one column per
    estimator with a covariance (`nees_states`).

    Args:
        result: a `MonteCarloResult`. probability: coverage of the bounds.
    """
    ts = result.ts
    filters = [est for est in result.estimators if est.nees_states]
    cols = max(1, len(filters))
    fig, axes = plt.subplots(2, cols, figsize=(4.5 * cols, 6), squeeze=False)
    for col, est in enumerate(filters):
        step = result.per_step[est.name]
        n_ok = step.runs_ok
        stats = (("nees", len(est.nees_states), step.anees), ("nis", est.nis_dof, step.anis))
        for row, (stat, dof, values) in enumerate(stats):
            ax = axes[row, col]
            ax.semilogy(ts, values, lw=0.8, label=f"A{stat.upper()} ({n_ok} runs)")
            if n_ok > 0 and dof > 0:
                lo, hi = chi2_bounds(n_ok, dof, probability)
                ax.axhline(lo, color="r", ls="--", lw=0.8, label=f"{probability:.0%} bounds")
                ax.axhline(hi, color="r", ls="--", lw=0.8)
            ax.set_title(f"{est.name}: A{stat.upper()} (dof {dof})")
            ax.set_xlabel("t [s]")
            ax.legend(fontsize="small")
    fig.tight_layout()
    return fig


def rmse_histogram_figure(result) -> Figure:
    """Histograms of the per-run RMSE of vx, vy, r over the good runs, one row per
    estimator.

    Args:
        result: a `MonteCarloResult`.
    """
    names = result.names
    fig, axes = plt.subplots(len(names), 3, figsize=(12, 3 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        run = result.per_run[name]
        ok = ~run.diverged
        for col, q in enumerate(QUANTITIES):
            ax = axes[row, col]
            values = run.rmse[ok, ESTIMATE_NAMES.index(q)]
            values = values[np.isfinite(values)]
            if values.size:
                ax.hist(values, bins=min(30, max(5, values.size // 4)))
            ax.set_title(f"{name}: RMSE {q} [{UNITS[q]}]")
    fig.tight_layout()
    return fig


def coverage_figure(result, summary: dict | None = None) -> Figure:
    """3-sigma coverage per quantity and estimator (bars), beside the 99.7% of a consistent
    filter; each bar is labelled with its mean (error / std)^2.

    Quantities without a std (NaN everywhere, e.g. unobservable) have no bar; an estimator
    whose runs all diverged is named in the title.

    Args:
        result: a `MonteCarloResult`. summary: its `summary()` (computed when None).
    """
    summary = result.summary() if summary is None else summary
    names = COVERAGE_NAMES
    tables = {n: summary[n].get("consistency") for n in result.names}
    shown = [n for n, table in tables.items() if table]
    fig, ax = plt.subplots(figsize=(max(7.0, 1.1 * len(names) + 3), 4))
    width = 0.8 / max(1, len(shown))
    for k, name in enumerate(shown):
        table = tables[name]
        xs = [i for i, q in enumerate(names) if q in table]
        cover = [100 * table[names[i]]["cover3"] for i in xs]
        bars = ax.bar(np.asarray(xs) + (k - (len(shown) - 1) / 2) * width, cover, width=width,
                      label=name)  # fmt: skip
        ax.bar_label(bars, labels=[f"{table[names[i]]['msz']:.2g}" for i in xs],
                     fontsize="x-small", rotation=90, padding=2)  # fmt: skip
    ax.axhline(99.73, color="k", ls="--", lw=0.8, label="99.7% (consistent)")
    ax.set_xticks(range(len(names)), names)
    ax.set_xlim(-0.6, len(names) - 0.4)
    ax.set_ylim(0, 115)
    ax.set_ylabel("samples with |error| <= 3 std [%]")
    notes = [f"all runs diverged: {', '.join(n for n, t in tables.items() if t is None)}",
             f"no std: {', '.join(n for n, t in tables.items() if t == {})}"]  # fmt: skip
    notes = [note for note in notes if not note.endswith(": ")]
    ax.set_title(f"3-sigma coverage over the window, {result.runs} runs (bar labels: mean z²)"
                 + "".join(f"\n{note}" for note in notes), fontsize="medium")  # fmt: skip
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return fig


def montecarlo_figures(result) -> dict[str, Figure]:
    """{file name: Figure}: "envelopes.png", "consistency.png", "rmse_hist.png",
    "coverage.png"."""
    return {
        "envelopes.png": envelope_figure(result),
        "consistency.png": consistency_figure(result),
        "rmse_hist.png": rmse_histogram_figure(result),
        "coverage.png": coverage_figure(result),
    }
