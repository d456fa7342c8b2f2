"""The reported outputs' std: state covariance plus the measured inputs' noise."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vke_jax as vk
from vke_jax.filters._innovation import output_moments


@pytest.fixture(scope="module")
def operating_point():
    # A state of the thesis manoeuvre at 0.5 s, where the longitudinal forces depend on the
    # wheel speeds strongly.
    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
                       rate=100.0, duration=0.5)  # fmt: skip
    k = -1
    s = traj.states[k]
    x = jnp.array([s[0], s[1], s[2], 0.0, 0.0, 0.0, 0.0, 1.0])
    u = jnp.array([traj.inputs[k, 0], s[3], s[4]])
    return x, u


def _sample_spread(model, x, P, u, Sigma_u, draws=40_000):
    rng = np.random.default_rng(0)
    xs = rng.multivariate_normal(np.asarray(x), np.asarray(P), draws)
    us = rng.multivariate_normal(np.asarray(u), np.asarray(Sigma_u), draws)
    ys = jax.vmap(model.outputs)(jnp.asarray(xs), jnp.asarray(us))
    return np.std(np.asarray(ys), axis=0)


def test_output_std_includes_input_noise(operating_point):
    x, u = operating_point
    # Small covariances, so that the linearisation is exact to well within the sampling
    # error of 40,000 draws (~0.4% in a std).
    model = vk.NonlinearDeterministicModel(wheel_speed_noise=(1e-4, 1e-4))
    P = jnp.diag(jnp.array([1e-6, 1e-6, 1e-8, 1e-8, 1e-8, 1e-8, 1e-8, 1e-6]))
    y, std = output_moments(model, x, P, u)
    spread = _sample_spread(model, x, P, u, model.input_noise())
    np.testing.assert_allclose(np.asarray(std), spread, rtol=0.03)
    # The input noise is most of the longitudinal forces' spread: leaving it out fails.
    state_only = output_moments(model.__class__(wheel_speed_noise=None), x, P, u)[1]
    longitudinal = [3, 5]  # Fxf, Fxr
    assert np.all(np.asarray(state_only)[longitudinal] < 0.5 * spread[longitudinal])


def test_exact_inputs_keep_the_state_formula(operating_point):
    x, u = operating_point
    model = vk.NonlinearDeterministicModel(wheel_speed_noise=None)
    P = jnp.diag(jnp.full(8, 1e-6))
    _, std = output_moments(model, x, P, u)
    J = jax.jacfwd(model.outputs)(x, u)
    np.testing.assert_allclose(
        np.asarray(std), np.sqrt(np.diag(np.asarray(J @ P @ J.T))), rtol=1e-12
    )
