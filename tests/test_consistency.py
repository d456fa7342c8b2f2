"""Consistency metrics: exact small cases, and a correctly tuned linear KF inside its bounds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import chi2

from vke_jax.estimators import get_estimator
from vke_jax.evaluation import consistency
from vke_jax.filters.continuous import ContinuousOptions
from vke_jax.filters.ekf import AbstractDesignModel, FilterOptions, NeesReference, run_filter

STEP = 0.1  # sample interval of the linear model [s]
Q_DIAG = (0.1, 1.0)  # spectral densities of the noise on position and velocity
R_POS = 0.05  # per-sample variance of the position measurement


class _DoubleIntegrator(AbstractDesignModel):
    """x = [p, v], p' = v + w1, v' = w2, z = p + n: linear, with A^2 = 0.

    `r_believed` is the filter's measurement variance (R_POS when correctly tuned).
    """

    r_believed: float = R_POS

    @property
    def state_names(self):
        return ("p", "v")

    @property
    def measurement_names(self):
        return ("p",)

    def dynamics(self, x, u):
        return jnp.stack([x[1], jnp.zeros_like(x[1])])

    def measurement(self, x, u):
        return x[:1]

    def process_noise(self):
        return jnp.diag(jnp.asarray(Q_DIAG))

    def measurement_noise(self):
        return jnp.asarray([[self.r_believed]])


def _discrete_model(h):
    """Phi and Qd exactly as the EKF core discretises this model over one step h.

    With A^2 = 0 RK4 is exact (Phi = I + A h) and the core's Qd = G h + (A G + G A^T) h^2/2
    (G = Q) is the process noise the truth must have for the filter to be correctly tuned.
    """
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    G = np.diag(Q_DIAG)
    Phi = np.eye(2) + A * h
    Qd = G * h + 0.5 * h * h * (A @ G + G @ A.T)
    return Phi, Qd


def _simulate_truth(key, x0_mean, P0, T):
    Phi, Qd = _discrete_model(STEP)
    k0, kw, kv = jax.random.split(key, 3)
    x0 = x0_mean + jnp.linalg.cholesky(P0) @ jax.random.normal(k0, (2,))
    w = jax.random.normal(kw, (T - 1, 2)) @ jnp.linalg.cholesky(jnp.asarray(Qd)).T

    def step(x, wk):
        x_next = jnp.asarray(Phi) @ x + wk
        return x_next, x_next

    _, rest = jax.lax.scan(step, x0, w)
    xs = jnp.concatenate([x0[None], rest])
    zs = xs[:, :1] + jnp.sqrt(R_POS) * jax.random.normal(kv, (T, 1))
    return xs, zs


def test_nees_exact():
    err = jnp.array([[1.0, 2.0], [0.5, 0.0]])
    P = jnp.stack([jnp.diag(jnp.array([1.0, 4.0])), jnp.array([[2.0, 0.5], [0.5, 1.0]])])
    expected = [1.0 + 1.0, float(np.array([0.5, 0.0]) @ np.linalg.solve(P[1], [0.5, 0.0]))]
    np.testing.assert_allclose(consistency.nees(err, P), expected, rtol=1e-12)


def test_select_covariance():
    P = jnp.arange(9.0).reshape(1, 3, 3)
    np.testing.assert_array_equal(
        consistency.select_covariance(P, (0, 2))[0], [[0.0, 2.0], [6.0, 8.0]]
    )


def test_chi2_bounds():
    lo, hi = consistency.chi2_bounds(100, 3)
    assert lo == pytest.approx(chi2.ppf(0.025, 300) / 100)
    assert hi == pytest.approx(chi2.ppf(0.975, 300) / 100)
    assert lo < 3 < hi
    with pytest.raises(ValueError, match="runs and dof must be >= 1"):
        consistency.chi2_bounds(0, 3)
    with pytest.raises(ValueError, match="probability must be in"):
        consistency.chi2_bounds(10, 3, probability=1.0)


def test_time_to_converge_and_friction_recovery():
    ts = jnp.arange(11.0) * 0.1
    err = jnp.stack([jnp.array([5, 3, 0.5, 2, 0.5, 0.1, 0, 0, 0, 0, 0.0]), jnp.ones(11) * 5], -1)
    tc = consistency.time_to_converge(ts, err, jnp.array([1.0, 1.0]))
    assert float(tc[0]) == pytest.approx(0.4)  # within 1 from sample 4 on (2 at sample 3)
    assert np.isnan(float(tc[1]))
    lam_true = jnp.where(ts >= 0.3, 0.4, 1.0)
    assert int(consistency.friction_change_index(lam_true)) == 3
    lam_hat = jnp.array([1.0, 1.0, 1.0, 0.9, 0.6, 0.45, 0.43, 0.41, 0.4, 0.4, 0.4])
    # |0.45 - 0.4| = 0.05 > 0.04; within 10% from sample 6 (t = 0.6), 0.3 s after the step.
    rec = consistency.friction_recovery_time(ts, lam_hat, lam_true, tolerance=0.1)
    assert float(rec) == pytest.approx(0.3)
    # First entry vs staying in the band: an estimate that leaves the band again.
    drifting = lam_hat.at[9:].set(0.2)
    first = consistency.friction_recovery_time(ts, drifting, lam_true, tolerance=0.1)
    assert float(first) == pytest.approx(0.3)
    stays = consistency.friction_recovery_time(ts, drifting, lam_true, settle=True)
    assert np.isnan(float(stays))
    assert np.isnan(float(consistency.friction_recovery_time(ts, lam_hat, jnp.ones(11))))


def test_anees_of_tuned_linear_kf_inside_bounds(key):
    """500 runs of a correctly tuned KF: ANEES and ANIS per step lie in their 95% bounds."""
    runs, T = 500, 60
    model = _DoubleIntegrator()
    x0_mean, P0 = jnp.array([0.0, 1.0]), jnp.diag(jnp.array([1.0, 0.5]))
    ts = jnp.arange(T, dtype=float) * STEP
    us = jnp.zeros((T, 1))
    options = FilterOptions(full_covariance=True, checkpoint=False)

    @jax.jit
    def one(k):
        xs, zs = _simulate_truth(k, x0_mean, P0, T)
        res = run_filter(model, x0_mean, P0, ts, us, zs, options=options)
        # The NEES inside the run (no covariance series), of both states and of v alone.
        light = dict(options=FilterOptions(checkpoint=False))
        both = run_filter(model, x0_mean, P0, ts, us, zs, **light,
                          reference=NeesReference((0, 1), xs))  # fmt: skip
        v = run_filter(model, x0_mean, P0, ts, us, zs, **light,
                       reference=NeesReference((1,), xs[:, 1:]))  # fmt: skip
        v_by_hand = consistency.nees(res.x[:, 1:] - xs[:, 1:],
                                     consistency.select_covariance(res.P, (1,)))  # fmt: skip
        return consistency.nees(res.x - xs, res.P), res.nis, both, v, v_by_hand

    nees, nis, both, v, v_by_hand = jax.vmap(one)(jax.random.split(key, runs))
    assert both.P is None and both.nees.shape == (runs, T)
    np.testing.assert_allclose(both.nees, nees, rtol=1e-12)
    np.testing.assert_allclose(v.nees, v_by_hand, rtol=1e-12)
    assert not np.allclose(v.nees, nees)
    anees = np.asarray(consistency.average_over_runs(nees))
    anis = np.asarray(consistency.average_over_runs(nis))
    nees_bounds, nis_bounds = consistency.chi2_bounds(runs, 2), consistency.chi2_bounds(runs, 1)
    # Each step is inside with probability 0.95; the averages over all steps must be too.
    assert consistency.fraction_inside(anees, nees_bounds) >= 0.85
    assert consistency.fraction_inside(anis, nis_bounds) >= 0.85
    assert nees_bounds[0] < anees.mean() < nees_bounds[1]
    assert nis_bounds[0] < anis.mean() < nis_bounds[1]


def test_anees_detects_a_mistuned_kf(key):
    """The same check fails when the filter's R is 4x too small (so the test has teeth)."""
    runs, T = 200, 60

    model = _DoubleIntegrator(r_believed=R_POS / 4.0)
    x0_mean, P0 = jnp.array([0.0, 1.0]), jnp.diag(jnp.array([1.0, 0.5]))
    ts = jnp.arange(T, dtype=float) * STEP

    @jax.jit
    def one(k):
        xs, zs = _simulate_truth(k, x0_mean, P0, T)
        res = run_filter(model, x0_mean, P0, ts, jnp.zeros((T, 1)), zs,
                         options=FilterOptions(full_covariance=True, checkpoint=False))  # fmt: skip
        return consistency.nees(res.x - xs, res.P)

    anees = np.asarray(consistency.average_over_runs(jax.vmap(one)(jax.random.split(key, runs))))
    assert consistency.fraction_inside(anees, consistency.chi2_bounds(runs, 2)) < 0.5


@pytest.mark.parametrize(
    "states, columns, match",
    [((), 1, "distinct state indices"), ((0, 0), 2, "distinct"), ((2,), 1, r"\[0, 2\)"),
     ((0, 1), 3, r"shape \(T, k\) = \(4, 2\)")],
)  # fmt: skip
def test_bad_nees_reference_raises_before_running(states, columns, match):
    ts = jnp.arange(4, dtype=float) * STEP
    reference = NeesReference(states, jnp.zeros((4, columns)))
    with pytest.raises(ValueError, match=match):
        run_filter(_DoubleIntegrator(), jnp.zeros(2), jnp.eye(2), ts, jnp.zeros((4, 1)),
                   jnp.zeros((4, 1)), reference=reference)  # fmt: skip


def test_nees_reference_with_continuous_time_raises_before_running():
    """The in-scan NEES is the discrete-time filter's: asking for it in continuous time is
    an error that names the way out, not a reference silently ignored."""
    nd = get_estimator("nd")
    reference = NeesReference(nd.nees_states, jnp.zeros((4, len(nd.nees_states))))
    with pytest.raises(ValueError, match="discrete time only; pass continuous=None"):
        nd.run(jnp.arange(4, dtype=float) * STEP, {}, jnp.zeros(8), jnp.eye(8),
               continuous=ContinuousOptions(), reference=reference)  # fmt: skip
