"""Filter consistency and convergence metrics: NEES, NIS, chi-square bounds, settling times.

A filter is *consistent* when its errors are as large as its covariance says. For a run with
state error e_k = x_hat_k - x_k and covariance P_k the normalised estimation error squared is
NEES_k = e_k^T P_k^{-1} e_k, chi-square with n degrees of freedom if the filter is correct;
the normalised innovation squared NIS_k = y_k^T S_k^{-1} y_k (`FilterResult.nis`) is
chi-square with m. Averaged over N independent runs (ANEES, ANIS), N * ANEES_k is
chi-square with N n degrees of freedom, which gives the two-sided bounds of `chi2_bounds`
(Bar-Shalom, Li and Kirubarajan, "Estimation with Applications to Tracking and Navigation",
2001, section 5.4). The coverage of the reported standard deviations (`coverage_sums`,
`coverage_table`, `coverage_stats`) asks the same per quantity: the share of samples with
|error| <= 3 std (99.7% for a consistent Gaussian filter) and the mean of (error / std)^2
(1 for a consistent filter), as `vke reproduce` and `vke montecarlo` report them.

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

from .._constants import ESTIMATE_NAMES
from .._linalg import normalised_square
from .._types import Array, ArrayLike, Bool, Float, ScalarLike


def nees_step(err: Float[Array, " n"], P: Float[Array, "n n"]) -> Float[Array, ""]:
    """e^T P^-1 e at one sample (Cholesky solve; NaN when P is not positive definite)."""
    return normalised_square(err, P)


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


def nees_nis_series(est, run, traj) -> tuple[Float[Array, " T"], Float[Array, " T"]]:
    """(NEES, NIS) per sample of one run of an estimator: the NEES over its states with a
    truth (`est.nees_states`, with their covariance block), NaN for an estimator without a
    covariance; the NIS NaN for one without measurements.

    Args:
        est: the estimator. run: its `EstimatorRun` on `traj` (T samples), with full
            covariances or its own NEES (`run_record(..., nees=True)`). traj: the true
            `Trajectory`.
    """
    nan = jnp.full(traj.ts.shape, jnp.nan)
    if not est.nees_states:
        return nan, nan
    res = run.result
    nis = res.nis if est.nis_dof else nan
    if res.nees is not None:  # computed inside the run (`run_record(..., nees=True)`)
        return res.nees, nis
    index = est.nees_states
    truth = est.truth_states(traj)
    if index == tuple(range(res.x.shape[-1])):  # every state has a truth: no selection
        err, cov = res.x - truth, res.P
    else:
        err = res.x[:, jnp.asarray(index)] - truth
        cov = select_covariance(res.P, index)
    return nees(err, cov), nis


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


# ------------------------------------------------- coverage of the reported standard deviations

# The quantities whose standard deviation a report judges: `ESTIMATE_NAMES` and lambda.
COVERAGE_NAMES = (*ESTIMATE_NAMES, "lam")
# |error| <= COVERAGE_SIGMAS std counts as covered (99.73% for a consistent Gaussian filter).
COVERAGE_SIGMAS = 3.0


def coverage_sums(
    err: Float[Array, "T k"], std: Float[Array, "T k"], mask: Bool[Array, " T"]
) -> tuple[Float[Array, " k"], Float[Array, " k"], Float[Array, " k"]]:
    """Per column, over the samples where `mask` holds: (covered, sum of z^2, counted).

    A sample counts where `mask` is True and both the error and the std are finite (a NaN
    std means "not reported" or "unobservable"); it is covered when |err| <= 3 std, and
    z = err / std. Pure `jnp` on one run: the sums of several runs add up, which is how a
    Monte-Carlo batch pools them without keeping any (T, k) series (`coverage_table`).

    Args:
        err: (T, k) estimate - truth, in the quantities' units. std: (T, k) the reported
            standard deviations, same units. mask: (T,) the samples to judge (a window).

    Returns:
        ((k,) covered samples, (k,) sum of z^2, (k,) counted samples), as floats.

    Example:
        >>> import jax.numpy as jnp
        >>> err = jnp.array([[0.5], [4.0], [1.0]]); std = jnp.ones((3, 1))
        >>> [a.tolist() for a in coverage_sums(err, std, jnp.array([True, True, False]))]
        [[1.0], [16.25], [2.0]]
    """
    counted = mask[:, None] & jnp.isfinite(err) & jnp.isfinite(std)
    safe_err = jnp.where(counted, err, 0.0)
    safe_std = jnp.where(counted, std, 1.0)
    covered = counted & (jnp.abs(safe_err) <= COVERAGE_SIGMAS * safe_std)
    # A zero std with an error is an infinite z (the claim "exact" was wrong).
    z2 = jnp.where(counted, (safe_err / jnp.where(safe_std > 0, safe_std, jnp.nan)) ** 2, 0.0)
    z2 = jnp.where(counted & (safe_std <= 0), jnp.where(safe_err == 0, 0.0, jnp.inf), z2)
    as_float = err.dtype
    return (jnp.sum(covered, axis=0).astype(as_float), jnp.sum(z2, axis=0),
            jnp.sum(counted, axis=0).astype(as_float))  # fmt: skip


def coverage_table(
    names: tuple[str, ...],
    covered: np.ndarray,
    z2: np.ndarray,
    counted: np.ndarray,
    ok: np.ndarray,
) -> dict[str, dict[str, float]]:
    """{name: {"cover3", "msz"}} pooled over the good runs from per-run `coverage_sums`.

    cover3 is the share of counted samples (all good runs, the window) with |error| <= 3
    std; msz the mean of (error / std)^2 over the same samples (1 for a consistent filter).
    A quantity with no counted sample (its std NaN everywhere: not reported, or
    unobservable) is absent.

    Args:
        names: the k quantities' names (a subset of `COVERAGE_NAMES`, say).
        covered, z2, counted: (N, k) per-run sums from `coverage_sums`.
        ok: (N,) bool, the runs to pool (the ones that did not diverge).

    Raises:
        ValueError: no run to pool (all N runs diverged, or N = 0).

    Example:
        >>> import numpy as np
        >>> one = np.ones((2, 1))
        >>> coverage_table(("vx",), one, 2 * one, 2 * one, np.array([True, True]))
        {'vx': {'cover3': 0.5, 'msz': 1.0}}
    """
    ok = np.asarray(ok, bool).reshape(-1)
    if not ok.any():
        raise ValueError(
            f"no consistency report over {ok.size} runs that all diverged (or none at all): "
            "the errors of a diverged filter say nothing about its covariance; look at the "
            "divergence reasons, or run more seeds or a milder batch."
        )
    covered, z2, counted = (np.asarray(a, float)[ok].sum(axis=0) for a in (covered, z2, counted))
    out = {}
    for j, name in enumerate(names):
        if counted[j] > 0:
            out[name] = {"cover3": float(covered[j] / counted[j]),
                         "msz": float(z2[j] / counted[j])}  # fmt: skip
    return out


def check_window_samples(ts: np.ndarray, window: tuple[float, float]) -> np.ndarray:
    """The (T,) mask of `window` on the times `ts`, checked to hold at least one sample.

    Raises:
        ValueError: the window holds no sample (e.g. it lies outside the run).
    """
    ts = np.asarray(ts, float)
    mask = (ts >= window[0]) & (ts <= window[1])
    if not mask.any():
        span = f"[{ts[0]:g}, {ts[-1]:g}] s" if ts.size else "no samples"
        raise ValueError(
            f"the window [{window[0]:g}, {window[1]:g}] s holds no sample of the run (t in "
            f"{span}): no consistency can be computed; choose a window inside the run."
        )
    return mask


def coverage_stats(
    err: Float[ArrayLike, "*runs T"],
    std: Float[ArrayLike, "*runs T"],
    mask: Bool[ArrayLike, " T"],
) -> dict[str, float]:
    """{"cover3", "msz"} of one quantity over all runs and the samples of `mask`.

    Args:
        err: (..., T) errors of any number of runs (estimate - truth). std: (..., T) the
            reported standard deviations (NaN samples are not counted). mask: (T,).

    Raises:
        ValueError: the mask holds no sample, or no sample has a finite std and error.

    Example:
        >>> import numpy as np
        >>> err = np.array([[0.5, 4.0], [1.0, -1.0]]); std = np.ones((2, 2))
        >>> coverage_stats(err, std, np.array([True, True]))
        {'cover3': 0.75, 'msz': 4.5625}
    """
    mask = np.asarray(mask, bool)
    if not mask.any():
        raise ValueError("the mask holds no sample: choose a window inside the run.")
    err = np.asarray(err, float)
    std = np.broadcast_to(np.asarray(std, float), err.shape)
    # Each run is one column of coverage_sums: one call for all of them.
    cols = [a.reshape(-1, mask.shape[0]).T for a in (err, std)]
    sums = coverage_sums(jnp.asarray(cols[0]), jnp.asarray(cols[1]), jnp.asarray(mask))
    covered, z2, counted = (np.asarray(a).sum().reshape(1, 1) for a in sums)  # (runs 1, k 1)
    table = coverage_table(("q",), covered, z2, counted, np.ones(1, bool))
    if "q" not in table:
        raise ValueError("no sample with a finite error and std inside the mask.")
    return table["q"]
