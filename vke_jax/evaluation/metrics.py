"""Error metrics of estimates against the simulator's truth."""

import jax.numpy as jnp
import numpy as np

from .._types import Array, Bool, Float
from ..vehicle.tire import burckhardt_mu


def window_mask(ts: Float[Array, " T"], window: tuple[float, float]) -> Bool[Array, " T"]:
    """True for the samples with window[0] <= t <= window[1]."""
    return (ts >= window[0]) & (ts <= window[1])


def rmse(
    estimate: Float[Array, "T k"], truth: Float[Array, "T k"], mask: Bool[Array, " T"]
) -> Float[Array, " k"]:
    """Root-mean-square error per column over the samples where `mask` is True.

    Args:
        estimate, truth: (T, k) in the quantities' own units.
        mask: (T,) samples to include.

    Returns:
        (k,) RMSE in the same units.
    """
    w = mask.astype(estimate.dtype)[:, None]
    return jnp.sqrt(jnp.sum(w * (estimate - truth) ** 2, axis=0) / jnp.sum(w))


def stats_over_runs(values: np.ndarray, ok: np.ndarray | None = None) -> dict:
    """Mean, standard deviation and 95th percentile of a per-run metric over the good runs.

    A host-side (NumPy) reduction of per-run numbers such as an RMSE, for summaries: the
    runs that diverged are left out by `ok`.

    Args:
        values: (N,) one number per run, in the metric's own units.
        ok: (N,) bool, the runs to include (e.g. ~diverged); None for all.

    Returns:
        {"mean", "std", "p95"}: floats in the metric's units, each None when no run is
        included. "std" is the population standard deviation (ddof 0).
    """
    v = np.asarray(values, float)
    if ok is not None:
        v = v[np.asarray(ok, bool)]
    if v.size == 0:
        return {"mean": None, "std": None, "p95": None}
    return {"mean": float(np.mean(v)), "std": float(np.std(v)),
            "p95": float(np.percentile(v, 95))}  # fmt: skip


def normalised_friction_curve(s: Float[Array, " n"], tire) -> Float[Array, " n"]:
    """mu(s) / max(mu) over the given slips: the Burckhardt curve's shape, without c1's scale.

    Args:
        s: (n,) resultant slips [-]. tire: `BurckhardtParams`.
    """
    mu = burckhardt_mu(s, tire)
    return mu / jnp.max(mu)


def friction_curve_error(tire, true_tire, s_max: float = 0.3, points: int = 301) -> float:
    """Largest gap between two normalised Burckhardt curves mu(s) / max(mu) on [0, s_max].

    The normalised curve is what NLL tuning can identify (c1 only scales it, like lambda).

    Args:
        tire, true_tire: `BurckhardtParams` (c1, c2, c3). s_max: largest resultant slip [-].
        points: samples of s.

    Returns:
        max |mu/max(mu) - mu_true/max(mu_true)| over the samples [-].
    """
    s = jnp.linspace(0.0, s_max, points)
    gap = normalised_friction_curve(s, tire) - normalised_friction_curve(s, true_tire)
    return float(jnp.max(jnp.abs(gap)))
