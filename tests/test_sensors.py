"""Sensors: noise statistics, explicit keys, vmap over keys, covariance checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose

from vke_jax import (
    DEFAULT_R0,
    BurckhardtParams,
    ThesisManeuver,
    VehicleParams,
    sample_sensors,
    simulate,
    smooth_wheel_speeds,
    true_measurements,
)


@pytest.fixture(scope="module")
def traj():
    """The thesis run at the thesis' 1000 Hz: 3001 samples."""
    return simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver())


_sample = jax.jit(lambda traj, key, R0: sample_sensors(traj, key=key, R0=R0))


def test_clean_signals_are_the_states_and_accelerations(traj):
    clean = np.asarray(true_measurements(traj))
    np.testing.assert_array_equal(clean[:, :3], np.asarray(traj.states)[:, 2:5])
    np.testing.assert_array_equal(clean[:, 3:], np.asarray(traj.accelerations))


def _noise_within_sampling_error(noise, R):
    n = noise.shape[0]
    sd = np.sqrt(np.diag(R))
    # 5-sigma bounds: the mean's sd is sqrt(R_ii / n), the variance's is R_ii sqrt(2 / n).
    assert np.all(np.abs(noise.mean(0)) < 5 * sd / np.sqrt(n))
    cov = np.cov(noise, rowvar=False)
    assert np.all(np.abs(np.diag(cov) - np.diag(R)) < 5 * np.diag(R) * np.sqrt(2.0 / n))
    corr = cov / np.outer(sd, sd)
    target = R / np.outer(sd, sd)
    assert np.all(np.abs(corr - target) < 5 / np.sqrt(n))


def test_noise_statistics_match_R0(traj, key):
    assert traj.ts.shape == (3001,)
    noise = np.asarray(_sample(traj, key, jnp.asarray(DEFAULT_R0)) - true_measurements(traj))
    _noise_within_sampling_error(noise, np.diag(DEFAULT_R0))


def test_full_covariance_is_honoured(traj, key):
    sd = np.sqrt(np.asarray(DEFAULT_R0))
    corr = np.eye(5)
    corr[3, 4] = corr[4, 3] = 0.6
    corr[1, 2] = corr[2, 1] = -0.4
    R = corr * np.outer(sd, sd)
    noise = np.asarray(_sample(traj, key, jnp.asarray(R)) - true_measurements(traj))
    _noise_within_sampling_error(noise, R)


def test_same_key_same_noise_and_different_keys_differ(traj, key):
    R0 = jnp.asarray(DEFAULT_R0)
    a = _sample(traj, key, R0)
    assert tree_allclose(a, _sample(traj, key, R0), rtol=0.0, atol=0.0)
    assert tree_allclose(a, sample_sensors(traj, key=key), rtol=0.0, atol=0.0)  # un-jitted
    b = _sample(traj, jax.random.fold_in(key, 1), R0)
    assert np.all(np.asarray(a) != np.asarray(b))


def test_vmap_over_keys_equals_loop(traj, key):
    keys = jax.random.split(key, 6)
    R0 = jnp.asarray(DEFAULT_R0)
    batched = jax.jit(jax.vmap(lambda k: sample_sensors(traj, key=k, R0=R0)))(keys)
    looped = jnp.stack([_sample(traj, k, R0) for k in keys])
    assert batched.shape == (6, 3001, 5)
    assert tree_allclose(batched, looped)


@pytest.mark.parametrize(
    ("R0", "match"),
    [
        ((1e-5, 0.1, -0.1, 0.01, 0.01), "R0 must be positive definite"),
        ((1e-5, 0.1, 0.0, 0.01, 0.01), "R0 must be positive definite"),
        (np.ones((5, 5)), "R0 must be positive definite"),
        (np.triu(np.ones((5, 5))), "R0 must be symmetric"),
        ((1e-5, 0.1, float("nan"), 0.01, 0.01), "R0 contains NaN or inf"),
        ((1e-5, 0.1, 0.1), r"R0 must have shape \(5,\) or \(5, 5\)"),
    ],
)
def test_bad_R0(traj, key, R0, match):
    with pytest.raises(ValueError, match=match):
        sample_sensors(traj, key=key, R0=R0)


def test_wheel_speed_smoothing_divides_the_noise_variance(traj, key):
    clean = true_measurements(traj)
    z = _sample(traj, key, DEFAULT_R0)
    smoothed = np.asarray(smooth_wheel_speeds(z, 9))
    z = np.asarray(z)
    assert np.array_equal(smoothed[:, [0, 3, 4]], z[:, [0, 3, 4]])
    noise = (smoothed - np.asarray(clean))[100:-100, 1:3]  # away from the repeated edges
    # 9-sample mean of white noise of variance 0.1 (the signal's own curvature adds ~nothing)
    assert np.allclose(noise.var(axis=0), 0.1 / 9, rtol=0.15)
    ramp = np.tile(np.arange(20.0)[:, None], (1, 5))
    assert np.allclose(np.asarray(smooth_wheel_speeds(ramp, 5))[2:-2], ramp[2:-2])
    assert np.array_equal(np.asarray(smooth_wheel_speeds(z, 1)), z)


@pytest.mark.parametrize("width, match", [(4, "odd positive"), (0, "odd positive"),
                                          (3001 + 2, "T >= width")])  # fmt: skip
def test_bad_smoothing_width(traj, key, width, match):
    with pytest.raises(ValueError, match=match):
        smooth_wheel_speeds(true_measurements(traj), width)
