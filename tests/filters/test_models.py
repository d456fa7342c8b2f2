"""The LS, ND and kinematic estimators: Jacobians, signals, the ND model at the truth,
eq (43), and the ND filter's convergence in its prediction sub-step."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose

from vke_jax import BurckhardtParams, ThesisManeuver, VehicleParams, simulate
from vke_jax.estimators import (
    DEFAULT_ND_OPTIONS,
    DEFAULT_ND_SUSPENSION_P0,
    input_nd_model,
    run_kinematic,
)
from vke_jax.evaluation.metrics import rmse, window_mask
from vke_jax.filters.ekf import FilterOptions, predict_with_transition, run_filter
from vke_jax.filters.models.kinematic import kinematic_estimate
from vke_jax.filters.models.linear_stochastic import LinearStochasticModel, ls_initial_state
from vke_jax.filters.models.nonlinear_deterministic import (
    NonlinearDeterministicModel,
    nd_initial_state,
)
from vke_jax.vehicle.sensors import sample_sensors, true_measurements

RATE = 1000.0
DURATION = 1.0
PROBE = 500  # t = 0.5 s: braking in the turn, slipping wheels, friction still 1
OFFSET = 0.5


@pytest.fixture(scope="module")
def traj():
    return simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=RATE,
                    duration=DURATION)  # fmt: skip


@pytest.fixture(scope="module")
def z(traj):
    return sample_sensors(traj, key=jax.random.key(0))


def nd_true_state(traj, k):
    s = traj.states[k]
    return jnp.stack([s[0], s[1], s[2], s[5], s[7], s[6], s[8], traj.lam[k]])


def ls_true_state(traj, k):
    s, F = traj.states[k], traj.forces[k]
    # Force derivatives by finite differences of the true forces (any realistic values do).
    dF = (traj.forces[k + 1] - traj.forces[k - 1]) * RATE / 2
    chains = [v for i in range(4) for v in (F[i], dF[i], 0.1 * dF[i])]
    return jnp.concatenate([s[:5], jnp.stack(chains)])


def central_difference(f, x, rel=1e-6):
    """(len f, len x) Jacobian by central differences, step relative to |x_i|."""
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        h = rel * max(1.0, abs(x[i]))
        e = np.zeros_like(x)
        e[i] = h
        cols.append(
            (np.asarray(f(jnp.asarray(x + e))) - np.asarray(f(jnp.asarray(x - e)))) / (2 * h)
        )
    return np.stack(cols, axis=-1)


def assert_jacobian_matches(f, x):
    f = jax.jit(f)
    exact = np.asarray(jax.jit(jax.jacfwd(f))(x))
    approx = central_difference(f, x)
    scale = np.abs(exact).max(axis=1, keepdims=True) + 1e-12  # per output row
    assert np.all(np.isfinite(exact))
    # Central differences at a relative step 1e-6 are good to ~1e-9 of each row's scale.
    worst = float(np.max(np.abs(exact - approx) / scale))
    assert worst < 1e-6, worst


def probe(traj):
    s, u = traj.states[PROBE], traj.inputs[PROBE]
    assert float(u[1]) > 0 and float(u[0]) > 0  # braking and steering
    assert abs(float(s[3]) * 0.33 - float(s[0])) > 0.1  # the front wheel slips
    return s, u


class TestJacobians:
    def test_nd_dynamics_and_measurement(self, traj):
        s, u1 = probe(traj)
        model = NonlinearDeterministicModel()
        x = nd_true_state(traj, PROBE)
        u = jnp.stack([u1[0], s[3], s[4]])
        for fn in (model.dynamics, model.measurement):
            assert_jacobian_matches(lambda x, fn=fn: fn(x, u), x)
            assert_jacobian_matches(lambda u, fn=fn: fn(x, u), u)

    def test_ls_dynamics_and_measurement(self, traj):
        _, u = probe(traj)
        model = LinearStochasticModel()
        x = ls_true_state(traj, PROBE)
        for fn in (model.dynamics, model.measurement):
            assert_jacobian_matches(lambda x, fn=fn: fn(x, u), x)
            assert_jacobian_matches(lambda u, fn=fn: fn(x, u), u)


def test_ls_needs_brake_torque(traj, z):
    with pytest.raises(ValueError, match="the LS filter needs the brake torque Tb"):
        LinearStochasticModel().signals(traj.inputs[:, 0], None, z)


def test_nd_signals_need_no_brake_torque(traj, z):
    u, y = NonlinearDeterministicModel().signals(traj.inputs[:, 0], None, z)
    assert tree_allclose(u, jnp.stack([traj.inputs[:, 0], z[:, 1], z[:, 2]], -1))
    assert tree_allclose(y, z[:, jnp.array([0, 3, 4])])


def test_models_at_the_truth_reproduce_the_plant(traj):
    """Noise-free: h at the true state and inputs is the plant's [r, ax, ay] (ND, LS), and
    the ND dynamics give the plant's body accelerations (the physics exists once)."""
    clean = true_measurements(traj)
    nd, ls = NonlinearDeterministicModel(), LinearStochasticModel()
    for k in (1, PROBE, 900):
        s = traj.states[k]
        u_nd = jnp.stack([traj.inputs[k, 0], s[3], s[4]])
        x_nd = nd_true_state(traj, k)
        assert tree_allclose(nd.measurement(x_nd, u_nd), clean[k, jnp.array([0, 3, 4])],
                             rtol=1e-9, atol=1e-9)  # fmt: skip
        assert tree_allclose(ls.measurement(ls_true_state(traj, k), traj.inputs[k]), clean[k],
                             rtol=1e-9, atol=1e-9)  # fmt: skip
        # vx_dot - r vy = ax: the ND dynamics' vx_dot against the plant's ax.
        f = nd.dynamics(x_nd, u_nd)
        assert tree_allclose(f[0] - s[2] * s[1], clean[k, 3], rtol=1e-9, atol=1e-9)


# One compiled ND program (default model and options) for the true-start and offset runs.
@pytest.fixture(scope="module")
def nd_runner(traj):
    model = input_nd_model()

    def make(options):
        @jax.jit
        def run(x0, P0, z):
            u, y = model.signals(traj.inputs[:, 0], None, z)
            return run_filter(model, x0, P0, traj.ts, u, y, options=options)

        return run

    return {
        1: make(DEFAULT_ND_OPTIONS),
        2: make(dataclasses.replace(DEFAULT_ND_OPTIONS, substeps=2)),
    }


def test_nd_at_the_true_state_has_innovations_like_the_noise(traj, z, nd_runner):
    x0 = nd_true_state(traj, 0)
    result = nd_runner[1](x0, 1e-8 * jnp.eye(8), z)
    assert not bool(result.diverged)
    before_drop = np.asarray(traj.ts) < 0.6
    nu = np.asarray(result.innovation)[before_drop]
    S = np.asarray(result.innovation_cov)[before_drop]
    # Innovations are zero-mean and as large as the filter says (chi-square(3) NIS, mean 3).
    nis = np.asarray(result.nis)[before_drop]
    assert 2.5 < nis.mean() < 3.5, nis.mean()
    sd = np.sqrt(np.diagonal(S, 0, 1, 2))
    np.testing.assert_array_less(np.abs((nu / sd).mean(axis=0)), 0.15)
    np.testing.assert_allclose((nu / sd).std(axis=0), 1.0, rtol=0.15)
    # The yaw-rate innovation is the sensor's noise (R = 1e-5): its std is ~3.2e-3 rad/s.
    np.testing.assert_allclose(nu[:, 0].std(), math.sqrt(1e-5), rtol=0.15)


def test_nd_converges_in_the_prediction_substep(traj, z, nd_runner):
    x0, P0 = nd_initial_state(OFFSET, vx0=traj.states[0, 0], suspension_P0=DEFAULT_ND_SUSPENSION_P0)
    mask = window_mask(traj.ts, (0.5, DURATION))
    truth = traj.states[:, :3]
    errors = {}
    for substeps, run in nd_runner.items():
        result = run(x0, P0, z)
        assert not bool(result.diverged)
        errors[substeps] = np.asarray(rmse(result.x[:, :3], truth, mask))
    vx1, vx2 = errors[1][0], errors[2][0]
    assert abs(vx2 - vx1) < max(0.1 * vx1, 0.01), (vx1, vx2)
    assert abs(errors[2][1] - errors[1][1]) < max(0.1 * errors[1][1], 0.01), errors


class TestKinematic:
    def test_equals_eq_43_on_a_hand_computed_input(self):
        delta = jnp.array([0.0, 0.1, -0.05])
        wf = jnp.array([75.0, 70.0, 60.0])
        wr = jnp.array([76.0, 72.0, 61.5])
        r = jnp.array([0.0, 0.2, -0.3])
        out = np.asarray(kinematic_estimate(delta, wf, wr, r))
        Rw, Lf, Lr = 0.33, 1.0, 1.45
        expected = [
            [Rw * (w_f * math.cos(d) + w_r) / 2, (Rw * w_f * math.sin(d) - Lf * y + Lr * y) / 2]
            for d, w_f, w_r, y in zip([0.0, 0.1, -0.05], [75.0, 70.0, 60.0], [76.0, 72.0, 61.5],
                                      [0.0, 0.2, -0.3], strict=True)
        ]  # fmt: skip
        np.testing.assert_allclose(out, expected, rtol=1e-15, atol=1e-15)
        # By hand: row 0 is Rw (75 + 76)/2 = 24.915 m/s, 0 m/s.
        assert out[0, 0] == pytest.approx(24.915, abs=1e-12) and out[0, 1] == 0.0
        # Row 1: vy = (0.33 * 70 * sin 0.1 + (1.45 - 1.0) * 0.2)/2.
        assert out[1, 1] == pytest.approx((23.1 * 0.09983341664682815 + 0.09) / 2, abs=1e-12)

    def test_run_kinematic_reports_only_vx_vy(self, traj, z):
        run = run_kinematic(traj, z)
        est = np.asarray(run.estimate)
        assert est.shape == (traj.ts.shape[0], 7)
        assert np.all(np.isfinite(est[:, :2])) and np.all(np.isnan(est[:, 2:]))
        expected = kinematic_estimate(traj.inputs[:, 0], z[:, 1], z[:, 2], z[:, 0])
        assert tree_allclose(run.estimate[:, :2], expected)
        assert not bool(run.diverged)


def test_nd_lambda_gain_factor_follows_the_reliability_of_its_sensitivity(traj):
    """Full gain while the tires work, almost none while the slip is lost in its own
    uncertainty (coasting), exactly the plain gain with lambda_gate = 0."""
    from vke_jax.estimators import default_nd_model
    from vke_jax.estimators.registry import get_estimator

    model = default_nd_model()
    x = get_estimator("nd").truth_states(traj)[PROBE]
    u = traj.inputs[PROBE, :1]
    present = jnp.ones(5, bool)
    P = jnp.diag(jnp.array([1e-6] * 7 + [1e-4, 1e-4, 1e-3, 1.0, 1.0]))
    factors = jax.jit(lambda m, *args: m.gain_scale(*args))

    def scale(*args, model=model):
        return factors(model, *args)

    braking = scale(x, P, u, present)
    assert np.all(np.asarray(braking)[np.arange(12) != 9] == 1.0)
    assert 0.99 < float(braking[9]) <= 1.0
    # Straight ahead with a slip of 1e-4, its std ~1.3e-3 (omega's 0.1 rad/s at 75 rad/s).
    spin = (1.0 + 1e-4) * x[0] / model.vehicle.Rw
    rolling = x.at[1:3].set(0.0).at[7:9].set(spin)
    u = jnp.zeros(1)
    uncertain = P.at[7, 7].set(0.01).at[8, 8].set(0.01)
    assert 0.0 <= float(scale(rolling, uncertain, u, present)[9]) < 0.01
    plain = default_nd_model(lambda_gate=0.0)
    assert float(scale(rolling, uncertain, u, present, model=plain)[9]) == 1.0
    # Only measured entries count: with ax and ay missing nothing measures lambda.
    assert float(scale(x, P, u, present.at[3:].set(False))[9]) == 1.0
    with pytest.raises(ValueError, match="lambda_gate"):
        default_nd_model(lambda_gate=-1.0)


def test_nd_jump_test_widens_the_prediction_by_what_the_innovation_shows(traj):
    """No extra variance below the threshold; above it, lambda's score in chi-square(1) units
    falls from t to t / (1 + t - c) once the variance is added."""
    from vke_jax.estimators import default_nd_model
    from vke_jax.estimators.registry import get_estimator
    from vke_jax.filters._innovation import innovation_terms, masked_measurement

    c = 25.0
    model = default_nd_model(lambda_jump=c, torque_jump=None)
    x = get_estimator("nd").truth_states(traj)[PROBE]
    u = traj.inputs[PROBE, :1]
    P = jnp.diag(jnp.array([1e-6] * 7 + [1e-4, 1e-4, 1e-4, 1e2, 1e2]))
    h = np.asarray(model.measurement(x, u))

    @jax.jit
    def terms(P, z):
        meas = masked_measurement(model, x, u, z)
        chol, info = innovation_terms(P, meas)
        return meas, info, model.adaptive_noise(x, P, u, 0.0, meas, info, chol)

    def score(P, z, i):
        meas, info, _ = terms(P, z)
        S_inv_h = np.linalg.solve(np.asarray(info.innovation_cov), np.asarray(meas.H)[:, i])
        return float(np.asarray(info.innovation) @ S_inv_h) ** 2 / float(meas.H[:, i] @ S_inv_h)

    # The measurement a friction 20% lower would give (ax, ay, the wheels unchanged).
    dropped = np.asarray(model.measurement(x.at[9].multiply(0.8), u))
    for z, jumps in ((h + 0.3 * (dropped - h), False), (dropped, True)):
        z = jnp.asarray(z)
        _, _, extra = terms(P, z)
        extra = np.asarray(extra)
        # Lambda's variance only: a (12, 12) matrix with one entry.
        assert np.all(extra[np.arange(12) != 9] == 0) and np.all(extra[:, np.arange(12) != 9] == 0)
        extra = np.diag(extra)
        t = score(P, z, 9)
        assert (t > c) == jumps and (extra[9] > 0) == jumps
        if jumps:
            t_after = score(P.at[9, 9].add(extra[9]), z, 9)
            assert math.isclose(t_after, t / (1 + t - c), rel_tol=1e-8)
            assert t > 50 and t_after < 1.5
    # Off by default (None): the plain random walk.
    meas, info, _ = terms(P, jnp.asarray(dropped))
    chol = jnp.linalg.cholesky(info.innovation_cov)
    assert (
        default_nd_model(lambda_jump=None, q_lambda_coasting=None, torque_jump=None).adaptive_noise(
            x, P, u, 0.0, meas, info, chol
        )
        is None
    )
    with pytest.raises(ValueError, match="lambda_jump"):
        default_nd_model(lambda_jump=0.0)


def test_nd_torque_jump_test_widens_the_wheel_speed_and_its_torque(traj):
    """A wheel speed running away from its prediction (a brake released) widens that wheel's
    speed by the q its score asks for and its torque by q (Iw / dt)^2; noise-sized
    innovations and the other wheel get nothing."""
    from vke_jax.estimators import DEFAULT_ND_TORQUE_JUMP_THRESHOLD, default_nd_model
    from vke_jax.estimators.registry import get_estimator
    from vke_jax.filters._innovation import innovation_terms, masked_measurement

    c = DEFAULT_ND_TORQUE_JUMP_THRESHOLD
    model = default_nd_model(lambda_jump=None, q_lambda_coasting=None)
    x = get_estimator("nd").truth_states(traj)[PROBE]
    u = traj.inputs[PROBE, :1]
    P = jnp.diag(jnp.array([1e-6] * 7 + [1e-4, 1e-4, 1e-4, 1e2, 1e2]))
    dt = 1e-3
    h = np.asarray(model.measurement(x, u))

    @jax.jit
    def terms(P, z):
        meas = masked_measurement(model, x, u, z)
        chol, info = innovation_terms(P, meas)
        return meas, info, model.adaptive_noise(x, P, u, jnp.asarray(dt), meas, info, chol)

    def score(P, z, i):
        meas, info, _ = terms(P, z)
        S_inv_h = np.linalg.solve(np.asarray(info.innovation_cov), np.asarray(meas.H)[:, i])
        return float(np.asarray(info.innovation) @ S_inv_h) ** 2 / float(meas.H[:, i] @ S_inv_h)

    sigma = float(np.sqrt(model.R[0, 0]))  # the front wheel speed's noise [rad/s]
    others = np.array([i not in (7, 10) for i in range(12)])
    # The accelerometers, which see no change, take part of the wheel speed's innovation
    # along its sensitivity: t is ~0.17 (offset / sigma)^2 here.
    for offset, jumps in ((1.0 * sigma, False), (16.0 * sigma, True)):
        z = jnp.asarray(h).at[0].add(offset)  # the front wheel faster than predicted
        extra = np.asarray(terms(P, z)[2])
        assert np.all(extra[others] == 0) and np.all(extra[:, others] == 0)
        t = score(P, z, 7)
        assert (t > c) == jumps and (extra[7, 7] > 0) == jumps
        if jumps:
            assert math.isclose(extra[10, 10], extra[7, 7] * (model.vehicle.Iw / dt) ** 2,
                                rel_tol=1e-12)  # fmt: skip
            t_after = score(P.at[7, 7].add(extra[7, 7]), z, 7)
            assert math.isclose(t_after, t / (1 + t - c), rel_tol=1e-8)
    with pytest.raises(ValueError, match="torque_jump"):
        default_nd_model(torque_jump=-1.0)


def test_nd_lambda_walks_while_the_tires_coast_and_not_while_they_work(traj):
    from vke_jax.estimators import DEFAULT_ND_Q_LAMBDA_COASTING, default_nd_model
    from vke_jax.estimators.registry import get_estimator
    from vke_jax.filters._innovation import innovation_terms, masked_measurement

    model = default_nd_model(lambda_jump=None, torque_jump=None)
    braking = get_estimator("nd").truth_states(traj)[PROBE]
    # Straight ahead, the wheels rolling free: no slip, no force, nothing sees lambda.
    rolling = braking.at[1:3].set(0.0).at[7:9].set(braking[0] / model.vehicle.Rw)
    P = jnp.diag(jnp.array([1e-6] * 7 + [1e-4, 1e-4, 1e-4, 1e2, 1e2]))
    dt = 1e-3

    @jax.jit
    def extra(x, u):
        meas = masked_measurement(model, x, u, model.measurement(x, u))
        chol, info = innovation_terms(P, meas)
        return model.adaptive_noise(x, P, u, jnp.asarray(dt), meas, info, chol)

    coasting = np.asarray(extra(rolling, jnp.zeros(1)))
    working = np.asarray(extra(braking, traj.inputs[PROBE, :1]))
    others = np.arange(12) != 9
    for m in (coasting, working):
        assert np.all(m[others] == 0) and np.all(m[:, others] == 0)
    coasting, working = np.diag(coasting), np.diag(working)
    assert math.isclose(coasting[9], dt * DEFAULT_ND_Q_LAMBDA_COASTING, rel_tol=1e-6)
    assert 0 <= working[9] < 1e-3 * coasting[9]


def test_structured_ls_propagation_equals_the_dense_one_on_a_full_run():
    # The thesis record (3 s at 1 kHz) with the thesis' LS, whose lateral forces blow up
    # after 1.8 s: rounding differences would grow there if the two forms differed.
    full = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=RATE,
                    duration=3.0)  # fmt: skip
    model = LinearStochasticModel(Q=jnp.linspace(0.05, 0.2, 17))  # a diagonal, not c I
    us, zs = model.signals(full.inputs[:, 0], full.inputs[:, 1],
                           sample_sensors(full, key=jax.random.key(1)))  # fmt: skip
    x0, P0 = ls_initial_state(0.5)
    runs = [jax.jit(lambda us, zs, s=s: run_filter(
        model, x0, P0, full.ts, us, zs, options=FilterOptions(structured=s)))(us, zs)
        for s in (True, False)]  # fmt: skip
    structured, dense = runs
    assert not bool(dense.diverged)
    for name in ("x", "P_diag", "outputs", "outputs_std", "innovation", "loglik"):
        a, b = np.asarray(getattr(structured, name)), np.asarray(getattr(dense, name))
        scale = np.max(np.abs(b), axis=0)  # per column: forces in N beside rates in rad/s
        assert np.max(np.abs(a - b) / np.where(scale > 0, scale, 1.0)) <= 1e-12, name
    # The transition the smoother uses, over several sub-steps from a state off the record.
    x, P = structured.x[1500], jnp.diag(structured.P_diag[1500]) + 0.1
    dt = jnp.asarray(0.004)
    a = predict_with_transition(model, x, P, us[1500], dt, substeps=3)
    b = predict_with_transition(model, x, P, us[1500], dt, substeps=3, structured=False)
    for p, q in zip(a, b, strict=True):
        np.testing.assert_allclose(p, q, rtol=1e-13, atol=1e-13 * float(jnp.max(jnp.abs(q))))

    class Midpoint(LinearStochasticModel):
        noise_discretisation = "midpoint"

    # Only the Taylor Qd is written out; another discretisation takes the dense form.
    assert Midpoint().propagate_covariance(jnp.eye(17), P, jnp.eye(17), dt) is None
