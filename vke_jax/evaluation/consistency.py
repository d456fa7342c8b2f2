"""Filter consistency and convergence metrics: NEES, NIS, chi-square bounds, settling times.

A filter is *consistent* when its errors are as large as its covariance says. For a run with
state error e_k = x_hat_k - x_k and covariance P_k the normalised estimation error squared is
NEES_k = e_k^T P_k^{-1} e_k, chi-square with n degrees of freedom if the filter is correct;
the normalised innovation squared NIS_k = y_k^T S_k^{-1} y_k (`FilterResult.nis`) is
chi-square with m. Averaged over N independent runs (ANEES, ANIS), N * ANEES_k is
chi-square with N n degrees of freedom, which gives the two-sided bounds of `chi2_bounds`
(Bar-Shalom, Li and Kirubarajan, "Estimation with Applications to Tracking and Navigation",
2001, section 5.4).

Everything except `chi2_bounds` is pure `jnp` on one run and `jit`s/`vmap`s; the solves use
the unrolled Cholesky of `vke_jax._linalg` (a LAPACK call inside a sharded batch can
deadlock on several CPU devices).

Example:
    >>> import jax.numpy as jnp
    >>> err = jnp.ones((4, 2)); P = jnp.broadcast_to(jnp.eye(2), (4, 2, 2))
    >>> nees(err, P).tolist()
    [2.0, 2.0, 2.0, 2.0]
    >>> lo, hi = chi2_bounds(100, 2)  # bounds of a 100-run ANEES of a 2-state filter
"""

import jax
import jax.numpy as jnp
import numpy as np

from .._linalg import cho_solve_unrolled, cholesky_unrolled, symmetrize
from .._types import Array, Bool, Float, ScalarLike


def nees_step(err: Float[Array, " n"], P: Float[Array, "n n"]) -> Float[Array, ""]:
    """e^T P^-1 e at one sample (Cholesky solve; NaN when P is not positive definite)."""
    chol = cholesky_unrolled(symmetrize(P))
    return err @ cho_solve_unrolled(chol, err[:, None])[:, 0]


def nees(err: Float[Array, "T n"], P: Float[Array, "T n n"]) -> Float[Array, " T"]:
    """NEES per sample, e_k^T P_k^-1 e_k, of one run.

    Args:
        err: (T, n) estimation error x_hat - x (the states whose truth is known; a subset of
            a filter's states with the matching sub-block of P is a valid marginal NEES).
        P: (T, n, n) the filter's covariance of those states.

    Returns:
        (T,) NEES, chi-square with n degrees of freedom for a consistent filter.
    """
    return jax.vmap(nees_step)(err, P)


def select_covariance(P: Float[Array, "T n n"], index) -> Float[Array, "T k k"]:
    """The (T, k, k) sub-block of P for the states `index` (a tuple of ints)."""
    idx = jnp.asarray(index)
    return P[:, idx[:, None], idx[None, :]]


def chi2_bounds(runs: int, dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of an N-run average of chi-square(dof) variables.

    [chi2.ppf((1 - p)/2, N dof) / N, chi2.ppf((1 + p)/2, N dof) / N]: an ANEES (or ANIS)
    of a consistent filter lies inside with probability p at each sample.

    Args:
        runs: N >= 1, the number of independent runs averaged.
        dof: degrees of freedom of one run's statistic (n for NEES, m for NIS), >= 1.
        probability: coverage p of the two-sided interval, in (0, 1).

    Returns:
        (lower, upper).
    """
    from scipy.stats import chi2

    if int(runs) < 1 or int(dof) < 1:
        raise ValueError(f"runs and dof must be >= 1, got runs={runs}, dof={dof}.")
    if not 0 < probability < 1:
        raise ValueError(f"probability must be in (0, 1), got {probability}.")
    total = int(runs) * int(dof)
    tail = 0.5 * (1.0 - probability)
    return (
        float(chi2.ppf(tail, total)) / int(runs),
        float(chi2.ppf(1.0 - tail, total)) / int(runs),
    )


def average_over_runs(
    values: Float[Array, "N T"], valid: Bool[Array, " N"] | None = None
) -> Float[Array, " T"]:
    """Mean over runs per sample (ANEES from per-run NEES, ANIS from NIS), `valid` runs only."""
    values = jnp.asarray(values)
    w = jnp.ones(values.shape[0], values.dtype) if valid is None else valid.astype(values.dtype)
    safe = jnp.where(w[:, None] > 0, values, 0.0)
    return jnp.sum(w[:, None] * safe, axis=0) / jnp.sum(w)


def fraction_inside(values: np.ndarray, bounds: tuple[float, float]) -> float:
    """Share of the (finite) entries of `values` inside [lower, upper]."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan")
    return float(np.mean((v >= bounds[0]) & (v <= bounds[1])))


def _settling_index(inside: Bool[Array, " T"]) -> Array:
    """Smallest k with inside[k:] all True (T when the last sample is outside)."""
    T = inside.shape[0]
    # One past the last sample outside (0 when none is): a single max-reduction.
    return jnp.max(jnp.where(inside, -1, jnp.arange(T))) + 1


def time_to_converge(
    ts: Float[Array, " T"],
    err: Float[Array, "T k"],
    band: Float[Array, " k"],
    *,
    start: ScalarLike = 0.0,
) -> Float[Array, " k"]:
    """First time from which |err| stays within `band` up to the end of the run, per column.

    Args:
        ts: (T,) sample times [s].
        err: (T, k) errors (estimate - truth) in the quantities' units; NaN counts as outside.
        band: (k,) half-widths of the band, same units.
        start: only samples with t >= start are considered [s].

    Returns:
        (k,) times [s] since ts[0] (so 0 means "within the band from the first sample");
        NaN where the error is outside the band at the last sample.
    """
    considered = ts >= start

    def one(column, half_width):
        inside = (jnp.abs(column) <= half_width) | ~considered
        index = _settling_index(inside)
        index = jnp.maximum(index, jnp.argmax(considered))
        T = ts.shape[0]
        t = ts[jnp.minimum(index, T - 1)] - ts[0]
        return jnp.where(index < T, t, jnp.nan)

    return jax.vmap(one, in_axes=(1, 0))(err, jnp.asarray(band, err.dtype))


def friction_change_index(lam_true: Float[Array, " T"], *, rtol: float = 1e-9) -> Array:
    """Index of the first sample from which the true lambda stays at its final level.

    A step gives the first sample after the step; a ramp, the end of the ramp. 0 means the
    friction never changes (no "new friction level").
    """
    final = lam_true[-1]
    at_final = jnp.abs(lam_true - final) <= rtol * jnp.maximum(jnp.abs(final), 1.0)
    return _settling_index(at_final)


def friction_recovery_time(
    ts: Float[Array, " T"],
    lam_hat: Float[Array, " T"],
    lam_true: Float[Array, " T"],
    *,
    tolerance: float = 0.1,
    settle: bool = False,
) -> Float[Array, ""]:
    """Time after a friction change until the lambda estimate comes within `tolerance`.

    The change is at `friction_change_index` (the first sample at the new level). The result
    is the time from there until |lam_hat - lam_true| <= tolerance |lam_true| first holds
    [s]; with `settle=True`, until it holds to the end of the run (stricter: lambda is only
    observable while the tires slip, so after a manoeuvre ends it may drift out of the band).
    NaN when the friction never changes or the estimate never gets there.

    Args:
        ts: (T,) times [s]. lam_hat, lam_true: (T,) estimated and true friction scale [-].
        tolerance: relative band (0.1: within 10% of the new level).
        settle: require the estimate to stay in the band to the end.
    """
    change = friction_change_index(lam_true)
    T = ts.shape[0]
    inside = jnp.abs(lam_hat - lam_true) <= tolerance * jnp.abs(lam_true)
    after = jnp.arange(T) >= change
    if settle:
        index = jnp.maximum(_settling_index(inside | ~after), change)
    else:
        index = jnp.where(jnp.any(inside & after), jnp.argmax(inside & after), T)
    t = ts[jnp.minimum(index, T - 1)] - ts[jnp.minimum(change, T - 1)]
    return jnp.where((change > 0) & (index < T), t, jnp.nan)


def tracking_rmse(
    estimate: Float[Array, " T"], truth: Float[Array, " T"], mask: Bool[Array, " T"]
) -> Float[Array, ""]:
    """RMSE of one signal over the samples where `mask` is True (e.g. lambda tracking)."""
    w = mask.astype(estimate.dtype)
    return jnp.sqrt(jnp.sum(w * (estimate - truth) ** 2) / jnp.sum(w))
