"""Interval constraints by PDF truncation: the truncated moments, the regression on the
other states, and the core's use of them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.stats
from helpers import ScalarModel

from vke_jax.filters.constraints import truncate, truncated_moments
from vke_jax.filters.ekf import FilterOptions, run_filter
from vke_jax.filters.models.nonlinear_deterministic import NonlinearDeterministicModel

moments = jax.jit(truncated_moments)


@pytest.mark.parametrize(
    "mean, var, lo, hi",
    [
        (0.0, 1.0, -1.0, 1.0),
        (5.0, 1.0, -1.0, 1.0),  # the mean 4 sigma outside
        (0.5, 1.0, 0.0, np.inf),  # one-sided
        (40.0, 1.0, -np.inf, 1.0),  # 39 sigma outside a one-sided bound
        (1.1, 1e6, 0.02, 1.5),  # the ND lambda prior against its bounds
        (-3.0, 4.0, -1.0, 2.0),
    ],
)
def test_truncated_moments_match_scipy(mean, var, lo, hi):
    sigma = np.sqrt(var)
    ref = scipy.stats.truncnorm((lo - mean) / sigma, (hi - mean) / sigma, loc=mean, scale=sigma)
    m, v = moments(*(jnp.asarray(a, float) for a in (mean, var, lo, hi)))
    np.testing.assert_allclose(float(m), ref.mean(), rtol=1e-9, atol=1e-12)
    # scipy's variance of a nearly uniform truncation is accurate to ~1e-4 only, and 39
    # sigma out jax's log_ndtr (2.5e-14 in the log) leaves ~5e-5 in 1 - b M - M^2.
    far = abs(mean - (hi if np.isfinite(hi) else lo)) / sigma > 20
    np.testing.assert_allclose(float(v), ref.var(), rtol=1e-3 if var > 1e3 or far else 1e-6)


def test_mean_hundreds_of_sigma_outside_gives_the_bound_not_nan():
    m, v = moments(*(jnp.asarray(a, float) for a in (300.0, 1.0, -1.0, 1.0)))
    # The limit: an exponential of rate 301 against the bound at 1.
    assert abs(float(m) - (1.0 - 1.0 / 301.0)) < 1e-4
    assert 0.0 < float(v) < 2.0 / 301.0**2
    assert jnp.isfinite(jax.grad(lambda mu: moments(mu, 1.0, -1.0, 1.0)[0])(300.0))


@pytest.mark.parametrize("inside", [3.0, 30.0, 38.0, 41.0, 45.0, 300.0])
def test_a_mean_far_inside_a_one_sided_bound_is_left_as_it_is(inside):
    # A mean `inside` sigma above a lower bound (and below an upper one): nothing to cut.
    for mean, lo, hi in ((inside, 0.0, np.inf), (-inside, -np.inf, 0.0)):
        m, v = moments(*(jnp.asarray(a, float) for a in (mean, 1.0, lo, hi)))
        ref = scipy.stats.truncnorm(lo - mean, hi - mean, loc=mean, scale=1.0)
        np.testing.assert_allclose(float(m), ref.mean(), rtol=1e-12)
        np.testing.assert_allclose(float(v), 1.0 if inside > 30 else ref.var(), rtol=1e-9)


def test_unbounded_and_far_bounds_change_nothing():
    x = jnp.array([0.3, -1.0])
    P = jnp.array([[0.04, 0.01], [0.01, 0.09]])
    inf = jnp.inf
    x1, P1 = truncate(x, P, jnp.array([-inf, -inf]), jnp.array([inf, inf]))
    np.testing.assert_array_equal(x1, x)
    np.testing.assert_array_equal(P1, P)
    x2, P2 = truncate(x, P, jnp.array([-10.0, -inf]), jnp.array([10.0, inf]))  # 50 sigma
    np.testing.assert_allclose(x2, x, atol=1e-14)
    np.testing.assert_allclose(P2, P, atol=1e-14)


def test_truncation_of_one_coordinate_moves_a_correlated_one_exactly():
    # For a joint Gaussian, E[x1 | a <= x0 <= b] and Var[x1 | ...] follow from the truncated
    # moments of x0 by the regression of x1 on x0; check them by quadrature.
    m = np.array([0.8, 2.0])
    P = np.array([[1.0, 0.6], [0.6, 0.5]])
    a, b = -0.5, 0.5
    x, Pt = truncate(jnp.asarray(m), jnp.asarray(P), jnp.array([a, -jnp.inf]),
                     jnp.array([b, jnp.inf]))  # fmt: skip
    pdf = scipy.stats.multivariate_normal(m, P).pdf

    def integral(g):
        value, _ = scipy.integrate.dblquad(
            lambda x1, x0: g(x0, x1) * pdf([x0, x1]), a, b, -10.0, 14.0, epsabs=1e-12
        )
        return value

    mass = integral(lambda x0, x1: 1.0)
    mean1 = integral(lambda x0, x1: x1) / mass
    var1 = integral(lambda x0, x1: (x1 - mean1) ** 2) / mass
    cov01 = integral(lambda x0, x1: (x0 - float(x[0])) * (x1 - mean1)) / mass
    np.testing.assert_allclose(float(x[1]), mean1, rtol=1e-7)
    np.testing.assert_allclose(float(Pt[1, 1]), var1, rtol=1e-6)
    np.testing.assert_allclose(float(Pt[0, 1]), cov01, rtol=1e-6)
    assert np.all(np.linalg.eigvalsh(np.asarray(Pt)) > 0)


def test_constrained_nd_filter_keeps_its_states_in_bounds():
    model = NonlinearDeterministicModel()
    lo, hi = model.state_bounds()
    T = 50
    ts = jnp.arange(T, dtype=float) * 1e-3
    us = jnp.tile(jnp.array([0.02, 25.0 / 0.3, 25.0 / 0.3]), (T, 1))
    zs = jnp.tile(jnp.array([0.05, -3.0, 2.0]), (T, 1))
    x0 = jnp.array([24.9, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0, 1.1])
    result = run_filter(model, x0, 1e6 * jnp.eye(8), ts, us, zs,
                        options=FilterOptions(constrain=True))  # fmt: skip
    bounded = np.isfinite(np.asarray(lo))
    x = np.asarray(result.x)[:, bounded]
    assert np.all(x >= np.asarray(lo)[bounded]) and np.all(x <= np.asarray(hi)[bounded])
    assert np.all(np.asarray(result.P_diag) > 0)


class Unbounded(ScalarModel):
    """x' = -x, z = x: a model with no state bounds."""

    def dynamics(self, x, u):
        return -x


def test_constrain_without_bounds_is_an_error():
    model = Unbounded()
    ts = jnp.arange(3, dtype=float) * 0.01
    with pytest.raises(ValueError, match=r"needs state bounds.*Unbounded\.state_bounds"):
        run_filter(model, jnp.zeros(1), jnp.eye(1), ts, jnp.zeros((3, 1)), jnp.zeros((3, 1)),
                   options=FilterOptions(constrain=True))  # fmt: skip


def test_gradients_through_the_constrained_filter_are_finite():
    # Tuning differentiates through the default ND filter, bounds included: one-sided,
    # two-sided and unbounded coordinates, a prior far wider than the bounds.
    lo = jnp.array([-jnp.inf, -1.0, 0.0])
    hi = jnp.array([jnp.inf, 1.0, jnp.inf])

    def loss(mean, log_var):
        P = jnp.diag(jnp.exp(log_var)) + 0.1
        x, Pt = truncate(mean, P, lo, hi)
        return jnp.sum(x**2) + jnp.sum(Pt)

    grads = jax.grad(loss, argnums=(0, 1))(jnp.array([0.5, 30.0, -2.0]),
                                           jnp.log(jnp.array([1.0, 1e6, 4.0])))  # fmt: skip
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)
    g = jax.grad(lambda m: moments(m, 1.0, -jnp.inf, 1.0)[0])(jnp.asarray(60.0))
    assert jnp.isfinite(g)
