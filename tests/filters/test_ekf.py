"""The continuous-discrete EKF core on a linear-Gaussian model equals the exact Kalman filter.

The reference below is a plain NumPy Kalman filter that uses the core's discretisation
(Phi = I + A h + (A h)^2/2, Qd = G h + (A G + G A^T) h^2/2, G = L Q L^T, state by RK4 of the
linear ODE, `substeps` sub-intervals) and the textbook update with `np.linalg.solve`. On a
linear model the EKF is exactly this filter, so the two agree to round-off.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxtyping
import numpy as np
import pytest
from helpers import ScalarModel, tree_allclose
from jax.test_util import check_grads

from vke_jax.filters import ekf
from vke_jax.filters._innovation import innovation_terms, masked_measurement
from vke_jax.filters.ekf import AbstractDesignModel, FilterOptions, run_filter, update
from vke_jax.filters.models.nonlinear_deterministic import (
    NonlinearDeterministicModel,
    nd_initial_state,
)

TOL = 1e-9


class LinearModel(AbstractDesignModel):
    """x_dot = A x + B u + L w, z = C x + D u + v (3 states, 1 input, 2 measurements)."""

    A: jax.Array
    B: jax.Array
    C: jax.Array
    D: jax.Array
    L: jax.Array
    Q: jax.Array
    R: jax.Array

    @property
    def state_names(self):
        return ("a", "b", "c")

    @property
    def measurement_names(self):
        return ("za", "zc")

    def dynamics(self, x, u):
        return self.A @ x + self.B @ u

    def measurement(self, x, u):
        return self.C @ x + self.D @ u

    def process_noise(self):
        return self.Q

    def measurement_noise(self):
        return self.R

    def noise_input(self, x, u):
        return self.L


def linear_model(**changes):
    values = dict(
        A=[[-0.5, 1.0, 0.0], [-2.0, -0.3, 0.5], [0.0, 0.0, -1.0]],
        B=[[0.0], [1.0], [0.2]],
        C=[[1.0, 0.0, 0.0], [0.0, 0.3, 1.0]],
        D=[[0.0], [0.1]],
        L=[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
        Q=[[0.3, 0.0], [0.0, 0.1]],
        R=[[0.05, 0.01], [0.01, 0.2]],
    )
    values.update(changes)
    return LinearModel(**{k: jnp.asarray(v, float) for k, v in values.items()})


class Divergent(ScalarModel):
    """x_dot = x^2 (finite-time blow-up from x > 0), z = x: explodes from a large x0."""

    def dynamics(self, x, u):
        return x**2


def reference_kf(model, x0, P0, ts, us, zs, substeps=1):
    """Exact discrete KF in NumPy with the core's discretisation; NaN rows of z skipped."""
    A, B, C, D, L, Q, R = (np.asarray(getattr(model, k)) for k in "ABCDLQR")
    n = A.shape[0]
    eye = np.eye(n)
    G = L @ Q @ L.T
    x, P = np.array(x0, float), np.array(P0, float)
    out = {k: [] for k in ("x", "P", "innovation", "S", "loglik", "nis", "count")}
    for k in range(len(ts)):
        if k > 0:
            h = (ts[k] - ts[k - 1]) / substeps
            u = us[k - 1]
            Ah = A * h
            Phi = eye + Ah + 0.5 * Ah @ Ah
            Qd = G * h + 0.5 * h * h * (A @ G + G @ A.T)
            for _ in range(substeps):

                def f(x, u=u):
                    return A @ x + B @ u

                k1 = f(x)
                k2 = f(x + 0.5 * h * k1)
                k3 = f(x + 0.5 * h * k2)
                k4 = f(x + h * k3)
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                P = Phi @ P @ Phi.T + Qd
        z = zs[k]
        ok = np.isfinite(z)
        Hs, Rs = C[ok], R[np.ix_(ok, ok)]
        y = z[ok] - (C @ x + D @ us[k])[ok]
        S = Hs @ P @ Hs.T + Rs
        K = np.linalg.solve(S, Hs @ P).T
        nis = float(y @ np.linalg.solve(S, y))
        loglik = -0.5 * (nis + np.linalg.slogdet(S)[1] + ok.sum() * np.log(2 * np.pi))
        x = x + K @ y
        IKH = eye - K @ Hs
        P = IKH @ P @ IKH.T + K @ Rs @ K.T
        innovation = np.zeros(z.shape)
        innovation[ok] = y
        S_full = np.full((z.size, z.size), np.nan)
        S_full[np.ix_(ok, ok)] = S
        for key, value in zip(out, (x, P, innovation, S_full, loglik, nis, ok.sum()), strict=True):
            out[key].append(np.array(value))
    return {k: np.array(v) for k, v in out.items()}


def make_data(T=60, *, seed=0, uniform=True, missing=0.0):
    rng = np.random.default_rng(seed)
    if uniform:
        ts = 0.02 * np.arange(T)
    else:
        ts = np.concatenate([[0.0], np.cumsum(rng.uniform(0.002, 0.08, T - 1))])
    us = np.sin(3.0 * ts)[:, None]
    x = np.array([1.0, 0.0, -0.5])
    zs = []
    for k in range(T):
        zs.append(np.array([x[0], 0.3 * x[1] + x[2]]) + rng.normal(0, [0.2, 0.4]))
        x = x + 0.02 * np.array([-0.5 * x[0] + x[1], -2 * x[0] - 0.3 * x[1] + us[k, 0], -x[2]])
    zs = np.array(zs)
    if missing:
        zs[rng.uniform(size=zs.shape) < missing] = np.nan
    return ts, us, zs


X0 = np.array([0.5, -0.2, 0.1])
P0 = np.diag([2.0, 1.0, 0.5]) + 0.1


def assert_matches(result, ref, check_cov=True):
    ok = np.isfinite(ref["S"])
    assert tree_allclose(np.asarray(result.x), ref["x"], rtol=TOL, atol=TOL)
    assert tree_allclose(np.asarray(result.P_diag), np.diagonal(ref["P"], 0, 1, 2), TOL, TOL)
    if check_cov:
        assert tree_allclose(np.asarray(result.P), ref["P"], rtol=TOL, atol=TOL)
    assert tree_allclose(np.asarray(result.innovation), ref["innovation"], TOL, TOL)
    assert np.allclose(np.asarray(result.innovation_cov)[ok], ref["S"][ok], rtol=TOL, atol=TOL)
    assert tree_allclose(np.asarray(result.loglik), ref["loglik"], rtol=TOL, atol=TOL)
    assert tree_allclose(np.asarray(result.nis), ref["nis"], rtol=TOL, atol=TOL)
    assert np.array_equal(np.asarray(result.num_measured), ref["count"])
    assert not bool(result.diverged)
    assert int(result.diverged_index) == len(ref["x"])


@pytest.fixture(scope="module")
def model():
    return linear_model()


@pytest.fixture(scope="module")
def data():
    return make_data()


@pytest.fixture(scope="module")
def plain(model, data):
    return run_filter(model, X0, P0, *data, options=FilterOptions(full_covariance=True))


def test_equals_the_exact_kalman_filter(model, data, plain):
    assert_matches(plain, reference_kf(model, X0, P0, *data))
    # The state outputs are the state, their std the root of P's diagonal.
    assert tree_allclose(plain.outputs, plain.x)
    assert tree_allclose(plain.outputs_std, jnp.sqrt(plain.P_diag))


def test_substeps_equal_the_reference_with_substeps(model, data):
    result = run_filter(model, X0, P0, *data, options=FilterOptions(substeps=3))
    assert_matches(result, reference_kf(model, X0, P0, *data, substeps=3), check_cov=False)


def test_nonuniform_times(model):
    data = make_data(seed=1, uniform=False)
    result = run_filter(model, X0, P0, *data, options=FilterOptions(full_covariance=True))
    assert_matches(result, reference_kf(model, X0, P0, *data))


def test_missing_entries_are_skipped(model):
    ts, us, zs = make_data(seed=2, missing=0.3)
    zs[5] = np.nan  # one sample with nothing measured: a pure prediction
    result = run_filter(model, X0, P0, ts, us, zs, options=FilterOptions(full_covariance=True))
    ref = reference_kf(model, X0, P0, ts, us, zs)
    assert ref["count"].min() == 0 and ref["count"].max() == 2
    assert_matches(result, ref)
    assert float(result.loglik[5]) == 0.0 and float(result.nis[5]) == 0.0


def test_masked_measurement_takes_missing_entries_out(model):
    x, u, P = jnp.asarray(X0), jnp.array([0.7]), jnp.asarray(P0)
    z = jnp.array([jnp.nan, 1.0])
    R = np.asarray(model.R)
    meas = masked_measurement(model, x, u, z)
    assert np.all(np.asarray(meas.H[0]) == 0.0) and float(meas.innovation[0]) == 0.0
    np.testing.assert_array_equal(meas.R, np.diag([1.0, R[1, 1]]))
    # The continuous-time filter's density: R dt on the measured block, still a unit entry.
    density = masked_measurement(model, x, u, z, interval=0.01)
    np.testing.assert_allclose(density.R, np.diag([1.0, R[1, 1] * 0.01]), rtol=1e-15)
    # `update` reports exactly the shared innovation terms of its prior.
    _, info = innovation_terms(P, meas)
    assert tree_allclose(update(model, x, P, z, u)[2], info, rtol=0, atol=0)


def test_input_jacobian_in_one_pass_or_two_agree():
    # The ND model measures its wheel-speed inputs: D = dh/du enters R.
    model = NonlinearDeterministicModel()
    x, _ = nd_initial_state(0.5)
    u, z = jnp.array([0.02, 75.0, 76.0]), jnp.array([0.01, jnp.nan, 0.3])
    joint = masked_measurement(model, x, u, z)
    separate = masked_measurement(model, x, u, z, joint_input_pass=False)
    assert tree_allclose(joint, separate, rtol=1e-13, atol=0)


def test_first_sample_is_an_update_without_prediction(model, data, plain):
    ts, us, zs = data
    x1, P1, _ = jax.jit(update)(model, jnp.asarray(X0), jnp.asarray(P0), jnp.asarray(zs[0]),
                                jnp.asarray(us[0]))  # fmt: skip
    assert tree_allclose(plain.x[0], x1, rtol=TOL, atol=TOL)
    assert tree_allclose(plain.P[0], P1, rtol=TOL, atol=TOL)
    assert tree_allclose(plain.innovation[0], zs[0] - model.measurement(X0, us[0]))
    # The prior is taken at ts[0], whatever ts[0] is (a time-invariant model: shift-invariant).
    shifted = run_filter(
        model, X0, P0, ts + 7.0, us, zs, options=FilterOptions(full_covariance=True)
    )
    assert tree_allclose(shifted.x, plain.x, rtol=TOL, atol=TOL)
    assert tree_allclose(shifted.P, plain.P, rtol=TOL, atol=TOL)


@pytest.mark.parametrize(
    "options",
    [
        FilterOptions(splits=5, split_samples=10, full_covariance=True),
        FilterOptions(iterations=3, full_covariance=True),
        FilterOptions(splits=3, split_samples=100, iterations=2, full_covariance=True),
    ],
    ids=["split", "iterated", "split-iterated"],
)
def test_split_and_iterated_updates_equal_the_plain_update(model, data, plain, options):
    result = run_filter(model, X0, P0, *data, options=options)
    assert tree_allclose(result, plain, rtol=TOL, atol=TOL)


class ConsideredModel(LinearModel):
    """The linear model with fixed factors on its gain's rows (state c a consider state)."""

    scale: jax.Array

    def gain_scale(self, x, P, u, present):
        return self.scale


SCALE = np.array([1.0, 0.4, 0.0])


def test_a_scaled_gain_is_applied_in_joseph_form_and_its_covariance_is_the_errors():
    base = linear_model()
    model = ConsideredModel(**{k: getattr(base, k) for k in "ABCDLQR"}, scale=jnp.asarray(SCALE))
    u, z = jnp.array([0.3]), jnp.array([0.9, -0.4])
    C, D, R = (np.asarray(getattr(base, k)) for k in "CDR")
    K = SCALE[:, None] * np.linalg.solve(C @ P0 @ C.T + R, C @ P0).T
    IKH = np.eye(3) - K @ C
    x_ref = X0 + K @ (z - C @ X0 - D @ u)
    P_ref = IKH @ P0 @ IKH.T + K @ R @ K.T
    for iterations in (1, 3):
        x, P, _ = update(model, jnp.asarray(X0), jnp.asarray(P0), z, u, iterations=iterations)
        assert np.allclose(x, x_ref, rtol=TOL, atol=TOL)
        assert np.allclose(P, P_ref, rtol=TOL, atol=TOL)
    # The consider state keeps its prior mean and variance.
    assert x_ref[2] == X0[2] and np.isclose(P_ref[2, 2], P0[2, 2], rtol=1e-14)
    # P is the covariance of the error actually made (not that of the optimal gain).
    rng = np.random.default_rng(1)
    draws = 40_000
    truth = X0 + rng.multivariate_normal(np.zeros(3), P0, draws)
    zs = truth @ C.T + np.asarray(u) @ D.T + rng.multivariate_normal(np.zeros(2), R, draws)
    post = jax.vmap(lambda z: update(model, jnp.asarray(X0), jnp.asarray(P0), z, u)[0])(
        jnp.asarray(zs)
    )
    spread = np.cov((np.asarray(post) - truth).T)
    scale = np.sqrt(np.outer(np.diag(P_ref), np.diag(P_ref)))
    assert np.allclose(spread, P_ref, rtol=0.04, atol=0.02 * scale)
    optimal = update(base, jnp.asarray(X0), jnp.asarray(P0), z, u)[1]
    assert not np.allclose(spread, optimal, rtol=0.04)


class JumpingModel(LinearModel):
    """The linear model with extra prior variances proportional to the first innovation's
    square (a stand-in for a jump test: it depends on the sample, as a real one does)."""

    weight: jax.Array

    def adaptive_noise(self, x, P, u, dt, meas, info, chol):
        return jnp.diag(self.weight * meas.innovation[0] ** 2)


WEIGHT = np.array([0.0, 2.0, 0.5])


def test_adaptive_noise_is_added_to_the_prior_before_gain_and_innovation_moments():
    base = linear_model()
    model = JumpingModel(**{k: getattr(base, k) for k in "ABCDLQR"}, weight=jnp.asarray(WEIGHT))
    u, z = jnp.array([0.3]), jnp.array([0.9, -0.4])
    C, D = np.asarray(base.C), np.asarray(base.D)
    extra = WEIGHT * (z[0] - C[0] @ X0 - D[0] @ u) ** 2
    x, P, info = update(model, jnp.asarray(X0), jnp.asarray(P0), z, u)
    x_ref, P_ref, info_ref = update(base, jnp.asarray(X0), jnp.asarray(P0 + np.diag(extra)), z, u)
    assert tree_allclose((x, P, info), (x_ref, P_ref, info_ref), rtol=TOL, atol=TOL)
    assert np.all(extra[1:] > 0.05)  # the case is not the plain update
    # The step reports the widened prediction (what the smoother takes as that sample's
    # process noise) and assimilates with it.
    ts = jnp.array([0.0, 0.1])
    us = jnp.stack([u, u])
    zs = jnp.stack([z, z])
    out = run_filter(model, X0, P0, ts, us, zs, options=FilterOptions(full_covariance=True))
    state = ekf.init_state(X0, P0, ts[0], us[0], never=2)
    state, _, _ = ekf._step(model, state, ts[0], us[0], zs[0], FilterOptions(), transition=True)
    x_pred, P_pred = ekf.predict(base, state.x, state.P, state.u, jnp.asarray(0.1))
    _, step_out, (_, P_pred_used, _) = ekf._step(
        model, state, ts[1], us[1], zs[1], FilterOptions(), transition=True
    )
    extra = WEIGHT * (z[0] - C[0] @ x_pred - D[0] @ u) ** 2
    assert np.allclose(P_pred_used, P_pred + np.diag(extra), rtol=TOL, atol=TOL)
    x_ref, P_ref, _ = update(base, x_pred, P_pred + jnp.diag(extra), z, u)
    assert np.allclose(step_out.x, x_ref, rtol=TOL, atol=TOL)
    assert np.allclose(out.P[1], P_ref, rtol=TOL, atol=TOL)


def test_vmap_over_seeds_equals_a_loop(model):
    ts, us, _ = make_data()
    zs = np.stack([make_data(seed=10 + s)[2] for s in range(3)])

    def one(z):
        return run_filter(model, X0, P0, ts, us, z)

    batched = jax.jit(jax.vmap(one))(jnp.asarray(zs))
    single = jax.jit(one)
    for s in range(3):
        assert tree_allclose(jax.tree.map(lambda a, s=s: a[s], batched), single(zs[s]))


def test_jit_equals_eager(model, data, plain):
    jitted = jax.jit(lambda m, d: run_filter(m, X0, P0, *d, options=FilterOptions(
        full_covariance=True)))(model, data)  # fmt: skip
    assert tree_allclose(jitted, plain)


def test_divergence_is_flagged_and_does_not_poison_a_batch():
    model = Divergent()
    ts = 0.1 * np.arange(40)
    us = np.zeros((40, 1))
    zs = np.zeros((40, 1))
    x0s = jnp.array([[0.0], [50.0]])
    out = jax.vmap(lambda x0: run_filter(model, x0, jnp.eye(1), ts, us, zs))(x0s)
    assert np.array_equal(np.asarray(out.diverged), [False, True])
    index = int(out.diverged_index[1])
    assert 0 < index < 40 and int(out.diverged_index[0]) == 40
    # Every reported number stays finite: the diverged run holds its last good estimate.
    assert np.all(np.isfinite(np.asarray(out.x))) and np.all(np.isfinite(np.asarray(out.P_diag)))
    assert np.all(np.asarray(out.x[1, index:]) == np.asarray(out.x[1, index - 1]))
    healthy = run_filter(model, x0s[0], jnp.eye(1), ts, us, zs)
    assert tree_allclose(jax.tree.map(lambda a: a[0], out), healthy)


@pytest.fixture
def without_jaxtyping():
    """The shape checks as a user meets them: the test suite's runtime type checker (which
    catches a length mismatch first, with its own message) switched off."""
    jaxtyping.config.update("jaxtyping_disable", True)
    yield
    jaxtyping.config.update("jaxtyping_disable", False)


class TestInputErrors:
    def run(self, model=None, x0=X0, P0=P0, data=None):
        ts, us, zs = make_data(T=8) if data is None else data
        return run_filter(linear_model() if model is None else model, x0, P0, ts, us, zs)

    def test_wrong_measurement_width(self):
        ts, us, zs = make_data(T=8)
        with pytest.raises(ValueError, match=r"measurements must have shape \(T, 2\)"):
            self.run(data=(ts, us, np.concatenate([zs, zs[:, :1]], axis=1)))

    def test_wrong_measurement_length(self, without_jaxtyping):
        ts, us, zs = make_data(T=8)
        with pytest.raises(ValueError, match=r"measurements must have shape .* = \(8, 2\), got"):
            self.run(data=(ts, us, zs[:-1]))

    def test_wrong_measurement_length_under_the_type_checker(self):
        ts, us, zs = make_data(T=8)
        with pytest.raises((ValueError, TypeError), match="zs"):
            self.run(data=(ts, us, zs[:-1]))

    def test_wrong_input_length(self, without_jaxtyping):
        ts, us, zs = make_data(T=8)
        with pytest.raises(ValueError, match=r"inputs must have shape \(8, p\) like ts"):
            self.run(data=(ts, us[:-1], zs))

    def test_wrong_state_shape(self, without_jaxtyping):
        with pytest.raises(ValueError, match=r"x0 must have shape \(3,\)"):
            self.run(x0=np.zeros(4))
        with pytest.raises(ValueError, match=r"P0 must have shape \(3, 3\)"):
            self.run(P0=np.eye(4))

    def test_nan_in_inputs(self):
        ts, us, zs = make_data(T=8)
        us[3, 0] = np.nan
        with pytest.raises(ValueError, match="inputs contains NaN.*interpolate them first"):
            self.run(data=(ts, us, zs))

    def test_times_not_increasing(self):
        ts, us, zs = make_data(T=8)
        ts[4] = ts[3]
        with pytest.raises(ValueError, match=r"ts must be strictly increasing; sample 4"):
            self.run(data=(ts, us, zs))

    def test_nan_in_x0(self):
        with pytest.raises(ValueError, match="x0 contains NaN"):
            self.run(x0=np.array([0.0, np.nan, 0.0]))

    def test_nan_in_P0(self):
        bad = P0.copy()
        bad[1, 1] = np.nan
        with pytest.raises(ValueError, match="P0 contains NaN or inf"):
            self.run(P0=bad)

    def test_P0_not_positive_definite(self):
        with pytest.raises(ValueError, match="P0 must be positive definite"):
            self.run(P0=np.diag([1.0, 0.0, 1.0]))

    def test_P0_not_symmetric(self):
        bad = P0.copy()
        bad[0, 1] += 0.5
        with pytest.raises(ValueError, match="P0 must be symmetric"):
            self.run(P0=bad)

    def test_R_not_positive_definite(self):
        with pytest.raises(ValueError, match=r"R \(measurement noise\) must be positive definite"):
            self.run(model=linear_model(R=[[0.1, 0.2], [0.2, 0.1]]))

    def test_negative_Q(self):
        with pytest.raises(ValueError, match=r"Q \(process noise\) must be positive semidefinite"):
            self.run(model=linear_model(Q=[[0.3, 0.0], [0.0, -0.1]]))

    def test_zero_Q_is_allowed(self):
        assert not bool(self.run(model=linear_model(Q=np.zeros((2, 2)))).diverged)

    def test_bad_options(self):
        with pytest.raises(ValueError, match="substeps must be an int >= 1"):
            FilterOptions(substeps=0)
        with pytest.raises(ValueError, match="iterations must be an int >= 1"):
            FilterOptions(iterations=0)
        with pytest.raises(ValueError, match="splits must be an int >= 1"):
            FilterOptions(splits=0)


def test_loglik_gradient_agrees_with_finite_differences(model):
    """Reverse mode through the checkpointed scan: d(total log-likelihood)/d(Q, R, x0)."""
    ts, us, zs = make_data(T=20)

    def total_loglik(q_scale, r_scale, x0):
        m = eqx.tree_at(lambda m: (m.Q, m.R), model, (model.Q * q_scale, model.R * r_scale))
        return jnp.sum(run_filter(m, x0, P0, ts, us, zs).loglik)

    args = (jnp.asarray(1.0), jnp.asarray(1.0), jnp.asarray(X0))
    check_grads(jax.jit(total_loglik), args, order=1, modes=("rev",), eps=1e-6)
