"""The ND design model with static load transfer (`NDStaticModel`, estimator "nd_static"):
its Jacobians, its loads against the 8-state ND model's suspension at rest, the estimator on
the thesis manoeuvre, and jit against eager. 250 Hz throughout to keep the test cheap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose
from test_models import assert_jacobian_matches

import vke_jax as vk
from vke_jax.evaluation.metrics import rmse, window_mask
from vke_jax.filters.models.nd_static import NDStaticModel, static_forces
from vke_jax.filters.models.nonlinear_deterministic import NonlinearDeterministicModel
from vke_jax.vehicle.body import heave_pitch_accelerations, normal_loads, suspension_forces
from vke_jax.vehicle.tire import tire_forces

RATE = 250.0
PROBE = 125  # t = 0.5 s: braking in the turn, slipping wheels, ~20% load transfer
OFFSET = 0.5
SEEDS = (0, 1, 2)
WINDOW = (0.5, 3.0)
# Measured (250 Hz, e = 0.5, seeds 0-3, default nd_static): vx 0.021-0.030 m/s, vy
# 0.030-0.035 m/s, r 0.0019-0.0022 rad/s. The bounds leave a margin of ~2.5x.
VX_BOUND, VY_BOUND, R_BOUND = 0.08, 0.08, 0.005


@pytest.fixture(scope="module")
def traj():
    return vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
                       rate=RATE)  # fmt: skip


def probe_point(traj):
    """(x, u) of the static model at the truth of sample PROBE, and the plant's args."""
    s, u1 = traj.states[PROBE], traj.inputs[PROBE]
    assert float(u1[1]) > 0 and float(u1[0]) > 0  # braking and steering
    x = jnp.stack([s[0], s[1], s[2], traj.lam[PROBE]])
    u = jnp.stack([u1[0], s[3], s[4]])
    return x, u


def test_jacobians_match_finite_differences(traj):
    """jacfwd of dynamics, measurement and outputs in x and u against central differences,
    per output row (all stacked into one function of [x, u]: one compile)."""
    model = NDStaticModel(q_lambda=0.01)
    x, u = probe_point(traj)

    def stacked(xu):
        x, u = xu[:4], xu[4:]
        return jnp.concatenate([model.dynamics(x, u), model.measurement(x, u),
                                model.outputs(x, u)])  # fmt: skip

    assert_jacobian_matches(stacked, jnp.concatenate([x, u]))


def loads_at_rest(forces, delta, vehicle):
    """The 8-state ND model's suspension at rest under given tire forces: z_s, theta with
    zero rates such that the heave and pitch accelerations (eqs (6)-(7)) vanish (a 2x2
    linear solve: both are affine in z_s, theta), and the normal loads (eqs (13)-(14))."""

    def accelerations(q):
        Sf, Sr = suspension_forces(q[0], q[1], 0.0, 0.0, vehicle)
        return jnp.stack(heave_pitch_accelerations(Sf, Sr, delta, forces, vehicle))

    q0 = jnp.zeros(2)
    q = jnp.linalg.solve(jax.jacfwd(accelerations)(q0), -accelerations(q0))
    Sf, Sr = suspension_forces(q[0], q[1], 0.0, 0.0, vehicle)
    return jnp.stack(normal_loads(Sf, Sr, vehicle)), q


@pytest.fixture(scope="module")
def setting(traj):
    p, tire = vk.VehicleParams(), vk.BurckhardtParams()
    x, u = probe_point(traj)
    args = (x[0], x[1], x[2], u[1], u[2], u[0], x[3])

    def forces_at(loads):
        return tire_forces(*args[:6], loads[0], loads[1], args[6], p, tire)

    def static():
        return static_forces(*args, p, tire)

    # The exact balance: iterate forces -> loads at rest -> forces to round-off.
    L0 = jnp.stack(normal_loads(0.0, 0.0, p))
    L = L0
    for _ in range(40):
        L, q = loads_at_rest(forces_at(L), u[0], p)
    return dict(p=p, x=x, u=u, forces_at=forces_at, static=static, L0=L0, L_star=L,
                q_star=q)  # fmt: skip


class TestStaticLoads:
    def test_closed_form_is_the_suspension_at_rest(self, setting):
        """The closed form is a fixed point of forces -> loads at rest -> forces."""
        s = setting
        loads, _ = loads_at_rest(s["static"](), s["u"][0], s["p"])
        assert tree_allclose(jnp.stack(s["static"]()), jnp.stack(s["forces_at"](loads)),
                             rtol=1e-11, atol=1e-8)  # fmt: skip

    def test_closed_form_equals_the_iterated_8_state_equilibrium(self, setting):
        s = setting
        L0, L_star = s["L0"], s["L_star"]
        transfer = float(jnp.max(jnp.abs(L_star - L0)))
        # Braking pitches load off the front axle (the thesis' eq (7) sign): ~20% here.
        assert float(L_star[0]) < float(L0[0]) and transfer > 0.1 * float(L0[0]), transfer
        F_star = jnp.stack(s["forces_at"](L_star))
        assert tree_allclose(jnp.stack(s["static"]()), F_star, rtol=1e-10, atol=1e-7)
        # Without the transfer the forces would be off by a tenth of themselves or more.
        assert float(jnp.max(jnp.abs(jnp.stack(s["forces_at"](L0)) - F_star))) > 100.0

    def test_the_8_state_model_is_at_rest_there(self, setting):
        """The 8-state ND model at (z_s*, theta*) with zero rates has zero heave and pitch
        accelerations and outputs the same forces as the static model."""
        s = setting
        x, u, q = s["x"], s["u"], s["q_star"]
        x8 = jnp.stack([x[0], x[1], x[2], q[0], 0.0, q[1], 0.0, x[3]])
        nd = NonlinearDeterministicModel()
        f8 = nd.dynamics(x8, u)
        assert abs(float(f8[4])) < 1e-9 and abs(float(f8[6])) < 1e-9, (f8[4], f8[6])
        static = NDStaticModel()
        assert tree_allclose(static.outputs(x, u), nd.outputs(x8, u), rtol=1e-9, atol=1e-6)
        # The planar dynamics agree too (same forces, same body equations).
        assert tree_allclose(static.dynamics(x, u)[:3], f8[:3], rtol=1e-9, atol=1e-8)


@pytest.fixture(scope="module")
def runs(traj):
    est = vk.get_estimator("nd_static")
    mask = window_mask(traj.ts, WINDOW)
    truth = traj.states[:, :3]

    @jax.jit
    @jax.vmap
    def run(key):
        out = est.run_record(traj, vk.sample_sensors(traj, key=key), OFFSET)
        return rmse(out.estimate[:, :3], truth, mask), out.diverged, out.estimate

    keys = jax.vmap(jax.random.key)(jnp.asarray(SEEDS))
    return run(keys)


def test_thesis_manoeuvre_converges(runs):
    errors, diverged, estimate = runs
    assert not np.any(np.asarray(diverged))
    assert np.all(np.isfinite(np.asarray(estimate[..., :7])))
    errors = np.asarray(errors)
    assert np.all(errors[:, 0] < VX_BOUND), errors
    assert np.all(errors[:, 1] < VY_BOUND), errors
    assert np.all(errors[:, 2] < R_BOUND), errors


def test_jit_equals_eager(traj, runs):
    """The eager run of seed SEEDS[0] equals the jitted, vmapped one of the `runs` fixture
    (no second compile of the whole program: eager compiles only the scan body)."""
    est = vk.get_estimator("nd_static")
    eager = est.run_record(traj, vk.sample_sensors(traj, key=jax.random.key(SEEDS[0])), OFFSET)
    _, diverged, estimate = runs
    assert not bool(eager.diverged) and not bool(diverged[0])
    assert tree_allclose(estimate[0], eager.estimate, rtol=1e-9, atol=1e-9)
