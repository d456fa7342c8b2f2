"""The 9-state plant and `simulate`: equilibria, symmetry, thesis ranges, convergence, an
independent scipy integration, pitch option, jit/vmap/grad, input validation, failures."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose
from scipy.integrate import solve_ivp

from vke_jax import (
    MIN_SPEED,
    BurckhardtParams,
    TabulatedManeuver,
    ThesisManeuver,
    VehicleParams,
    initial_state,
    plant_dynamics,
    sample_times,
    simulate,
)

RATE = 200.0  # Hz; every compiled simulation in this file shares ts of shape (601,)
VEHICLE = VehicleParams()
TIRE = BurckhardtParams()
THESIS = ThesisManeuver()
X0 = initial_state(25.0)
TRACES = [0]
# Near zero slip a force is ~ (c1 c2 - c3) Fz sx ~ 1e5 N times a slip that is a difference of
# nearly equal speeds: a state's last-bit rounding moves it by ~1e-6 N.
FORCE_ATOL = 1e-5


def _simulate(vehicle, tire, maneuver, x0, rtol, atol):
    TRACES[0] += 1  # a Python side effect: runs once per trace, never when cached
    return simulate(vehicle, tire, maneuver, x0, rate=RATE, rtol=rtol, atol=atol)


_sim_jit = eqx.filter_jit(_simulate)


def _traced(module):
    """Python-float leaves as arrays: `filter_jit` treats Python floats as static (one compile
    per value), arrays as traced (one compile per structure)."""
    return jax.tree.map(lambda leaf: jnp.asarray(leaf, float), module)


def sim(vehicle=VEHICLE, tire=TIRE, maneuver=THESIS, x0=X0, tol=1e-8):
    """The compiled simulation: parameters, manoeuvre and tolerances are all traced, so any
    values (of one structure) reuse one compile."""
    vehicle, tire, maneuver = _traced(vehicle), _traced(tire), _traced(maneuver)
    return _sim_jit(vehicle, tire, maneuver, x0, jnp.asarray(tol), jnp.asarray(tol))


@pytest.fixture(scope="module")
def thesis():
    return sim()


@pytest.fixture(scope="module")
def thesis_tight():
    return sim(tol=1e-10)


# ---------------------------------------------------------------------------------------------
# Physics
# ---------------------------------------------------------------------------------------------


def test_free_rolling_is_an_equilibrium():
    x_dot, out = jax.jit(plant_dynamics)(X0, 0.0, 0.0, 1.0, VEHICLE, TIRE)
    assert np.all(np.asarray(x_dot) == 0.0)
    assert np.all(np.asarray(out.forces) == 0.0)
    traj = sim(maneuver=ThesisManeuver(torque=0.0, steer_angle=0.0))
    assert np.all(np.asarray(traj.states) == np.asarray(X0)[None, :])


def test_straight_braking_keeps_vy_and_r_exactly_zero():
    traj = sim(maneuver=ThesisManeuver(steer_angle=0.0))
    states = np.asarray(traj.states)
    assert np.all(states[:, 1] == 0.0) and np.all(states[:, 2] == 0.0)
    assert np.all(np.asarray(traj.forces)[:, [1, 3]] == 0.0)
    assert states[-1, 0] < 20.0  # it did brake


def test_thesis_manoeuvre_ranges(thesis):
    """MODEL.md section 3 / thesis Figures 4 and 16."""
    states = np.asarray(thesis.states)
    assert bool(thesis.stats.success)
    assert states[0, 0] == 25.0
    assert 19.0 <= states[-1, 0] <= 20.0
    assert np.max(np.abs(states[:, 1])) < 1.0
    assert -0.2 <= np.min(states[:, 2]) and np.max(states[:, 2]) <= 0.6
    assert thesis.ts.shape == (601,) and float(thesis.ts[-1]) == 3.0


def test_trajectory_converges_as_tolerances_tighten():
    reference = np.asarray(sim(tol=1e-11).states)
    errors = [
        np.max(np.abs(np.asarray(sim(tol=tol).states) - reference)) for tol in (1e-5, 1e-7, 1e-9)
    ]
    assert errors[0] > errors[1] > errors[2], errors
    assert errors[2] < 1e-6, errors


def _scipy_reference(ts, maneuver=THESIS, vehicle=VEHICLE, tire=TIRE):
    """The same vector field, integrated by scipy's DOP853, piecewise between jump times."""
    field = jax.jit(lambda x, d, tb, lam: plant_dynamics(x, d, tb, lam, vehicle, tire)[0])
    jumps = [float(t) for t in np.asarray(maneuver.jump_times())]
    edges = [float(ts[0]), *[t for t in jumps if ts[0] < t < ts[-1]], float(ts[-1])]
    x = np.asarray(X0)
    out = np.full((ts.shape[0], 9), np.nan)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        u = [float(v) for v in maneuver.inputs(0.5 * (a + b))]  # constant on (a, b)
        sol = solve_ivp(
            lambda t, y, u=u: np.asarray(field(jnp.asarray(y), *u)),
            (a, b),
            x,
            method="DOP853",
            rtol=1e-10,
            atol=1e-10,
            # DOP853 takes steps of up to 0.09 s here, and its dense output between steps is
            # then off by ~3e-5 rad/s in the wheel speeds (its step ends agree to ~5e-8):
            # capping the step at the sample interval keeps the interpolant as good as a step.
            max_step=float(ts[1] - ts[0]),
            dense_output=True,
        )
        assert sol.success, sol.message
        inside = (ts >= a) & (ts <= b)
        out[inside] = sol.sol(ts[inside]).T
        x = sol.y[:, -1]
    return out


def test_agrees_with_independent_scipy_dop853(thesis_tight):
    reference = _scipy_reference(np.asarray(thesis_tight.ts))
    assert tree_allclose(np.asarray(thesis_tight.states), reference, rtol=0.0, atol=1e-6)


def test_textbook_pitch_loads_the_front_axle_under_braking():
    straight = ThesisManeuver(steer_angle=0.0)
    thesis = sim(maneuver=straight)
    textbook = sim(vehicle=VehicleParams(pitch_model="textbook"), maneuver=straight)
    braking = (np.asarray(thesis.ts) > 0.1) & (np.asarray(thesis.ts) < 1.8)
    static = float(thesis.loads[0, 0])
    Fzf_thesis = np.asarray(thesis.loads)[braking, 0]
    Fzf_textbook = np.asarray(textbook.loads)[braking, 0]
    assert np.all(Fzf_textbook > Fzf_thesis)
    assert np.all(Fzf_textbook > static) and np.all(Fzf_thesis < static)


# ---------------------------------------------------------------------------------------------
# Transformations
# ---------------------------------------------------------------------------------------------


def _stack(modules):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *modules)


def test_vmap_over_parameter_sets_equals_loop():
    vehicles = [eqx.tree_at(lambda p: p.m, VEHICLE, m) for m in np.linspace(1150.0, 1450.0, 8)]
    tires = [BurckhardtParams(c2=c2) for c2 in np.linspace(18.0, 34.0, 8)]
    # Batched and unbatched kernels round differently; at loose tolerances the adaptive
    # steps amplify that to ~1e-10 relative, so compare at a tight one (same step counts).
    run = lambda v, t: sim(v, t, tol=1e-10)  # noqa: E731
    batched = eqx.filter_vmap(run, in_axes=(0, 0))(_stack(vehicles), _stack(tires))
    looped = _stack([run(v, t) for v, t in zip(vehicles, tires, strict=True)])
    assert tree_allclose(batched.stats.num_accepted, looped.stats.num_accepted, rtol=0, atol=0)
    assert tree_allclose(batched.states, looped.states)
    assert tree_allclose(batched.forces, looped.forces, atol=FORCE_ATOL)
    assert not tree_allclose(batched.states[0], batched.states[-1])


def test_jit_equals_eager(thesis):
    eager = simulate(VEHICLE, TIRE, THESIS, X0, rate=RATE, rtol=1e-8, atol=1e-8)
    assert tree_allclose(eager.states, thesis.states)
    assert tree_allclose(eager.forces, thesis.forces, atol=FORCE_ATOL)


def test_second_call_does_not_recompile():
    sim(x0=initial_state(24.0))
    before = TRACES[0]
    traj = sim(x0=initial_state(23.0), maneuver=ThesisManeuver(torque=1200.0), tol=1e-7)
    traj.states.block_until_ready()
    assert TRACES[0] == before


def _objective(params, simulation=_simulate):
    """A scalar of the trajectory: final speed plus mean squared side slip velocity."""
    m, c2 = params
    vehicle = eqx.tree_at(lambda p: p.m, _traced(VEHICLE), m)
    tire = eqx.tree_at(lambda p: p.c2, _traced(TIRE), c2)
    traj = simulation(vehicle, tire, _traced(THESIS), X0, jnp.asarray(1e-10), jnp.asarray(1e-10))
    return traj.states[-1, 0] + 1e3 * jnp.mean(traj.states[:, 1] ** 2)


def test_gradients_wrt_mass_and_c2_match_finite_differences():
    params = jnp.array([1301.0, 26.0])
    grad = np.asarray(jax.jit(jax.grad(_objective))(params))
    assert np.all(grad != 0.0)
    for i in range(2):
        e = jnp.zeros(2).at[i].set(1e-3 * params[i])
        up, down = _objective(params + e, _sim_jit), _objective(params - e, _sim_jit)
        fd = float(up - down) / (2 * float(e[i]))
        assert grad[i] == pytest.approx(fd, rel=1e-4), (i, grad[i], fd)


# ---------------------------------------------------------------------------------------------
# Bad input: a ValueError naming the problem, before any solve
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("m", 0.0, r"VehicleParams\.m must be > 0.*Masses"),
        ("mb", -1.0, r"VehicleParams\.mb must be > 0"),
        ("Iz", 0.0, r"VehicleParams\.Iz must be > 0.*inertias"),
        ("Ip", -5.0, r"VehicleParams\.Ip must be > 0"),
        ("Iw", 0.0, r"VehicleParams\.Iw must be > 0"),
        ("Rw", 0.0, r"VehicleParams\.Rw must be > 0"),
        ("Ksf", -1.0, r"VehicleParams\.Ksf must be > 0"),
        ("Ksr", 0.0, r"VehicleParams\.Ksr must be > 0"),
        ("m", float("nan"), r"VehicleParams\.m must be finite"),
    ],
)
def test_bad_vehicle_parameters(field, value, match):
    with pytest.raises(ValueError, match=match):
        VehicleParams(**{field: value})


def test_bad_tire_parameters():
    with pytest.raises(ValueError, match=r"BurckhardtParams\.c2 must be > 0"):
        BurckhardtParams(c2=0.0)
    with pytest.raises((ValueError, TypeError), match="zero_slip"):
        BurckhardtParams(zero_slip="clip")  # a TypeError when jaxtyping checks the Literal


@pytest.mark.parametrize("vx0", [0.0, -3.0, 0.5 * MIN_SPEED])
def test_initial_speed_too_low(vx0):
    with pytest.raises(ValueError, match=r"vx0 = .* m/s: the slips are undefined.*MIN_SPEED"):
        simulate(VEHICLE, TIRE, THESIS, initial_state(vx0), rate=RATE)


@pytest.mark.parametrize("ts", [[0.0, 0.1, 0.1, 0.2], [0.0, 0.2, 0.1]])
def test_non_increasing_sample_times(ts):
    with pytest.raises(ValueError, match="sample times must be strictly increasing"):
        simulate(VEHICLE, TIRE, THESIS, ts=np.array(ts))


@pytest.mark.parametrize("rate", [0.0, -100.0, float("nan")])
def test_bad_rate(rate):
    with pytest.raises(ValueError, match="sample rate must be a positive number of Hz"):
        simulate(VEHICLE, TIRE, THESIS, rate=rate)
    with pytest.raises(ValueError, match="sample rate"):
        sample_times(rate)


@pytest.mark.parametrize("column", ["times", "delta", "Tb", "lam"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nan_or_inf_in_input_table(column, bad):
    table = {
        "times": np.linspace(0.0, 3.0, 4),
        "delta": np.zeros(4),
        "Tb": np.zeros(4),
        "lam": np.ones(4),
    }
    table[column][2] = bad
    with pytest.raises(
        ValueError, match=rf"TabulatedManeuver\.{column} (contains NaN or inf|must be finite)"
    ):
        TabulatedManeuver(**table)


def test_bad_tolerances():
    with pytest.raises(ValueError, match="rtol and atol must be > 0"):
        simulate(VEHICLE, TIRE, THESIS, rate=RATE, rtol=0.0)


# ---------------------------------------------------------------------------------------------
# A solve that fails says why
# ---------------------------------------------------------------------------------------------


def test_failing_solve_raises_with_the_reason():
    with pytest.raises(RuntimeError, match="max_steps"):  # diffrax says why, via equinox
        simulate(VEHICLE, TIRE, THESIS, rate=RATE, max_steps=5, record_steps=False)


def test_failing_solve_without_throw_reports_failure():
    traj = simulate(VEHICLE, TIRE, THESIS, rate=RATE, max_steps=5, record_steps=False, throw=False)
    assert not bool(traj.stats.success)
    assert int(traj.stats.num_steps) == 5
