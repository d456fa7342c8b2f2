"""The continuous-time (Kalman-Bucy) EKF: Riccati steady state, sample-rate convergence to
the continuous-discrete filter, the thesis manoeuvre, and failure reporting."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from vke_jax.estimators import CONTINUOUS_ND_SUSPENSION_P0, input_nd_model
from vke_jax.filters.continuous import (
    ContinuousSolveError,
    _error_norm,
    check_solves,
    failure_message,
    run_continuous_filter,
)
from vke_jax.filters.ekf import AbstractDesignModel, run_filter
from vke_jax.filters.models.nonlinear_deterministic import nd_initial_state
from vke_jax.vehicle.maneuvers import ThesisManeuver
from vke_jax.vehicle.params import BurckhardtParams, VehicleParams
from vke_jax.vehicle.plant import simulate
from vke_jax.vehicle.sensors import sample_sensors
from vke_jax.workflows.reproduction import THESIS_OFFSETS


class LinearModel(AbstractDesignModel):
    """x' = A x + B u + w, z = H x + v: a damped oscillator seen through its position."""

    A: jax.Array
    B: jax.Array
    H: jax.Array
    Q: jax.Array
    R: jax.Array

    def __init__(self):
        self.A = jnp.array([[0.0, 1.0], [-4.0, -0.8]])
        self.B = jnp.array([[0.0], [1.0]])
        self.H = jnp.array([[1.0, 0.0]])
        self.Q = jnp.diag(jnp.array([0.05, 1.0]))
        self.R = jnp.array([[1e-2]])

    @property
    def state_names(self):
        return ("p", "v")

    @property
    def measurement_names(self):
        return ("p",)

    def dynamics(self, x, u):
        return self.A @ x + self.B @ u

    def measurement(self, x, u):
        return self.H @ x

    def process_noise(self):
        return self.Q

    def measurement_noise(self):
        return self.R


def _record(rate, duration, key):
    ts = jnp.arange(int(round(rate * duration)) + 1, dtype=float) / rate
    us = jnp.cos(3.0 * ts)[:, None]
    noise = 0.1 * jax.random.normal(key, ts.shape)[:, None]
    zs = (0.3 * jnp.sin(2.0 * ts) + 0.1 * jnp.sin(7.0 * ts))[:, None] + noise
    return ts, us, zs


@pytest.mark.parametrize("form", ["covariance", "information"])
def test_steady_state_covariance_solves_the_care(form):
    model = LinearModel()
    rate = 100.0
    ts, us, zs = _record(rate, 6.0, jax.random.key(1))
    result, stats = run_continuous_filter(
        model, jnp.zeros(2), jnp.eye(2), ts, us, zs, rtol=1e-10, atol=1e-10, form=form,
        full_covariance=True,
    )  # fmt: skip
    check_solves(stats)
    Rc = np.asarray(model.R) / rate
    care = scipy.linalg.solve_continuous_are(
        np.asarray(model.A).T, np.asarray(model.H).T, np.asarray(model.Q), Rc
    )
    np.testing.assert_allclose(
        np.asarray(result.P[-1]), care, rtol=1e-6, atol=1e-6 * np.abs(care).max()
    )
    assert not bool(result.diverged)


def test_continuous_discrete_filter_approaches_continuous_mode_as_rate_rises():
    model = LinearModel()
    x0, P0 = jnp.array([0.2, -0.1]), 0.5 * jnp.eye(2)
    gaps = []
    for rate in (250.0, 1000.0, 4000.0):
        ts, us, zs = _record(rate, 1.0, jax.random.key(2))
        cont, stats = run_continuous_filter(model, x0, P0, ts, us, zs, rtol=1e-9, atol=1e-9)
        check_solves(stats)
        disc = run_filter(model, x0, P0, ts, us, zs)
        late = ts >= 0.2
        gaps.append(float(jnp.max(jnp.abs(cont.x[late] - disc.x[late]))))
    assert gaps[0] > gaps[1] > gaps[2], gaps
    assert gaps[2] < 0.25 * gaps[0], gaps


def test_max_steps_exhaustion_is_reported_per_run_not_as_nans():
    model = LinearModel()
    ts, us, zs = _record(100.0, 1.0, jax.random.key(3))

    def one(rtol):
        return run_continuous_filter(
            model, jnp.zeros(2), jnp.eye(2), ts, us, zs, rtol=rtol, atol=rtol, max_steps=150
        )

    # Only the tight run needs more than 150 steps (100 samples force at least 100).
    result, stats = jax.jit(jax.vmap(one))(jnp.array([1e-3, 1e-12]))
    assert np.asarray(stats.success).tolist() == [True, False]
    assert np.asarray(result.diverged).tolist() == [False, True]
    assert np.all(np.isfinite(np.asarray(result.x)))
    assert "maximum number of solver steps" in failure_message(int(stats.result[1]))
    with pytest.raises(
        ContinuousSolveError,
        match=r"1 of 2 continuous-time filter solves failed:\n  run \(1,\): The maximum",
    ):
        check_solves(stats)
    with pytest.raises(ContinuousSolveError, match="offset 1: The maximum number of solver steps"):
        check_solves(stats, labels=lambda idx: f"offset {idx[0]}")


def test_bad_form_is_rejected():
    model = LinearModel()
    ts, us, zs = _record(100.0, 0.1, jax.random.key(0))
    with pytest.raises(ValueError, match="form must be one of"):
        run_continuous_filter(model, jnp.zeros(2), jnp.eye(2), ts, us, zs, form="sqrt")


@pytest.fixture(scope="module")
def thesis_traj():
    return simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver())


def _nd_batch(traj, seeds, offsets=THESIS_OFFSETS, max_steps=200_000):
    model = input_nd_model()

    @jax.jit
    def run(e, key):
        z = sample_sensors(traj, key=key)
        u, y = model.signals(traj.inputs[:, 0], None, z)
        x0, P0 = nd_initial_state(
            e, vx0=traj.states[0, 0], suspension_P0=CONTINUOUS_ND_SUSPENSION_P0
        )
        result, stats = run_continuous_filter(
            model, x0, P0, traj.ts, u, y, max_steps=max_steps, record_steps=False
        )
        late = (traj.ts >= 0.5)[:, None]
        err = jnp.max(jnp.where(late, jnp.abs(result.x[:, :3] - traj.states[:, :3]), 0.0), axis=0)
        return result.diverged, stats.success, err

    keys = jax.vmap(jax.random.key)(jnp.arange(seeds))
    e = jnp.asarray(offsets, float)
    return jax.vmap(jax.vmap(run, in_axes=(None, 0)), in_axes=(0, None))(e, keys)


def _check_nd(out):
    diverged, success, err = (np.asarray(a) for a in out)
    assert success.all(), success
    assert not diverged.any(), diverged
    # Not just "no flag": after 0.5 s vx, vy are within 0.5 m/s and r within 0.05 rad/s.
    assert (err[..., :2] < 0.5).all() and (err[..., 2] < 0.05).all(), err.max(axis=(0, 1))


def test_continuous_nd_does_not_diverge_on_the_thesis_maneuver(thesis_traj):
    _check_nd(_nd_batch(thesis_traj, seeds=2))


@pytest.mark.slow
def test_continuous_nd_does_not_diverge_over_16_seeds_at_four_offsets(thesis_traj):
    # All 64 runs in one vmapped solve, as `vke reproduce --mode continuous` runs them.
    _check_nd(_nd_batch(thesis_traj, seeds=16, max_steps=8_000))


@pytest.mark.parametrize("lanes", [1, 64, 128])
def test_error_norm_counts_nan_as_infinite_at_every_batch_size(lanes):
    # XLA's CPU max-reduction dropped NaN at >= 64 vmapped lanes (an all-NaN error became
    # -inf, which diffrax accepts): every 64-lane continuous solve then froze its step size.
    error = np.full((lanes, 72), np.nan)
    error[::2, :5] = 3.0
    error[1::4] = -2.0
    norm = np.asarray(jax.jit(jax.vmap(_error_norm))(jnp.asarray(error)))
    expected = np.where(np.isnan(error).any(axis=1), np.inf, np.abs(error).max(axis=1))
    np.testing.assert_array_equal(norm, expected)


def test_explicit_solver_choice_is_honoured():
    model = LinearModel()
    ts, us, zs = _record(100.0, 0.2, jax.random.key(4))
    _, a = run_continuous_filter(model, jnp.zeros(2), jnp.eye(2), ts, us, zs)
    _, b = run_continuous_filter(
        model, jnp.zeros(2), jnp.eye(2), ts, us, zs, solver=diffrax.Tsit5()
    )
    assert bool(a.success) and bool(b.success)
    assert 0 < float(a.min_step) <= float(a.mean_step)
