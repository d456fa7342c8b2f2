"""The tire law as a choice: Magic Formula tyres through `tire_forces`, the plant and ND."""

import pathlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vke_jax.filters.models.nd_static import NDStaticModel
from vke_jax.filters.models.nonlinear_deterministic import NonlinearDeterministicModel
from vke_jax.vehicle.magic_formula import MagicFormulaParams, magic_formula_forces
from vke_jax.vehicle.maneuvers import ThesisManeuver
from vke_jax.vehicle.params import BurckhardtParams, VehicleParams
from vke_jax.vehicle.plant import simulate
from vke_jax.vehicle.tire import (
    WHEELS_PER_AXLE,
    axle_slip,
    check_tire,
    combined_slip_force,
    tire_forces,
)

TIR = pathlib.Path(__file__).parent.parent / "data" / "mf61_all_coefficients.tir"
VEHICLE = VehicleParams()
# vx, vy, r, omega_f, omega_r, delta, Fzf, Fzr, lam: braking and steering left
STATE = (25.0, 0.3, 0.1, 70.0, 72.0, 0.05, 7000.0, 6000.0, 0.8)


@pytest.fixture(scope="module")
def tyre():
    return MagicFormulaParams.from_tir(TIR)


def test_mf_axle_forces_are_two_wheels_at_the_mapped_slips(tyre):
    vx, vy, r, wf, wr, delta, Fzf, Fzr, lam = STATE
    Fxf, Fyf, Fxr, Fyr = tire_forces(*STATE, VEHICLE, tyre)
    # The map, written out: ISO-W alpha is minus the thesis' alpha; kappa along the heading.
    v_lat = vy + VEHICLE.Lf * r
    alpha_thesis = delta - np.arctan(v_lat / vx)
    v_cx = np.hypot(vx, v_lat) * np.cos(alpha_thesis)
    kappa = (VEHICLE.Rw * wf - v_cx) / v_cx
    scaled = eqx.tree_at(lambda t: (t.LMUX, t.LMUY), tyre, (lam * tyre.LMUX, lam * tyre.LMUY))
    Fx1, Fy1 = magic_formula_forces(kappa, -alpha_thesis, 0.0, Fzf / 2, scaled)
    np.testing.assert_allclose([Fxf, Fyf], [2 * Fx1, 2 * Fy1], rtol=1e-12)
    assert WHEELS_PER_AXLE == 2
    # Braking wheels (R omega < v) give Fx < 0, a left steer Fy > 0 (left), as Burckhardt.
    burck = tire_forces(*STATE, VEHICLE, BurckhardtParams())
    assert np.sign(float(Fxf)) == np.sign(float(burck[0])) == -1
    assert np.sign(float(Fyf)) == np.sign(float(burck[1])) == 1
    assert np.sign(float(Fyr)) == np.sign(float(burck[3]))


def test_a_front_rear_pair_picks_each_axles_law(tyre):
    burck = BurckhardtParams()
    mixed = tire_forces(*STATE, VEHICLE, (tyre, burck))
    all_mf = tire_forces(*STATE, VEHICLE, tyre)
    vx, vy, r, wf, wr, delta, Fzf, Fzr, lam = STATE
    rear = combined_slip_force(axle_slip(vx, vy - VEHICLE.Lr * r, wr, 0.0, VEHICLE.Rw),
                               Fzr, lam, burck)  # fmt: skip
    assert float(mixed[0]) == float(all_mf[0]) and float(mixed[1]) == float(all_mf[1])
    assert float(mixed[2]) == float(rear[0]) and float(mixed[3]) == float(rear[1])


def test_lambda_scales_the_peak_not_the_stiffness(tyre):
    def fx(lam, wf):
        state = (25.0, 0.0, 0.0, wf, 25.0 / VEHICLE.Rw, 0.0, 7000.0, 6000.0, lam)
        return tire_forces(*state, VEHICLE, tyre)[0]

    free = 25.0 / VEHICLE.Rw
    stiffness = [float(jax.grad(fx, argnums=1)(lam, free)) for lam in (0.5, 1.0)]
    assert stiffness[0] == pytest.approx(stiffness[1], rel=1e-2)
    wheel = jnp.linspace(0.6, 1.0, 4001) * free  # braking slips 0 ... -0.4 span the peak
    peaks = [float(jnp.max(-jax.vmap(lambda w, lam=lam: fx(lam, w))(wheel))) for lam in (0.5, 1.0)]
    assert peaks[0] == pytest.approx(0.5 * peaks[1], rel=1e-5)  # the peak is lam Dx (+ SVx)


def test_simulate_with_a_magic_formula_tire(tyre):
    traj = simulate(VEHICLE, tyre, ThesisManeuver(), rate=100.0, duration=1.0)
    states = np.asarray(traj.states)
    assert np.all(np.isfinite(states)) and bool(traj.stats.success)
    assert states[-1, 0] < states[0, 0] - 1.0  # braking slows the car down
    assert np.all(np.asarray(traj.loads) > 0)


def test_nd_model_with_a_magic_formula_tire_has_finite_jacobians(tyre):
    model = NonlinearDeterministicModel(tire=tyre)
    x = jnp.array([24.0, 0.2, 0.05, 0.0, 0.0, 0.0, 0.0, 1.0])
    u = jnp.array([0.03, 70.0, 71.0])
    F = jax.jacfwd(model.dynamics)(x, u)
    H = jax.jacfwd(model.measurement)(x, u)
    assert np.all(np.isfinite(np.asarray(F))) and np.all(np.isfinite(np.asarray(H)))
    assert float(H[1, 7]) != 0.0  # lambda is seen through ax, as with Burckhardt


def test_nd_static_refuses_a_magic_formula_tire(tyre):
    model = NDStaticModel(tire=tyre)
    x, u = jnp.array([24.0, 0.2, 0.05, 1.0]), jnp.array([0.03, 70.0, 71.0])
    with pytest.raises(ValueError, match="nd_static.*proportional to the normal load.*'nd'"):
        model.dynamics(x, u)


def test_check_tire_at_the_vehicle_loads_names_the_axle(tyre):
    check_tire(tyre, VEHICLE)
    bad = eqx.tree_at(lambda t: t.PDX2, tyre, -5.0)  # Dx < 0 at 1.5 x the static load
    check_tire((tyre, BurckhardtParams()), VEHICLE)
    with pytest.raises(ValueError, match=r"front tyre: Dx = .*PDX1"):
        check_tire((bad, tyre), VEHICLE)


def test_the_burckhardt_path_is_the_thesis_formula_to_the_bit():
    def before_dispatch(vx, vy, r, omega_f, omega_r, delta, Fzf, Fzr, lam, vehicle, tire):
        # tire_forces' body before the tire law became a choice (git history).
        front = axle_slip(vx, vy + vehicle.Lf * r, omega_f, delta, vehicle.Rw)
        rear = axle_slip(vx, vy - vehicle.Lr * r, omega_r, 0.0, vehicle.Rw)
        Fxf, Fyf = combined_slip_force(front, Fzf, lam, tire)
        Fxr, Fyr = combined_slip_force(rear, Fzr, lam, tire)
        return Fxf, Fyf, Fxr, Fyr

    for tire in (BurckhardtParams(), BurckhardtParams(zero_slip="threshold")):
        for run in (lambda f: f, jax.jit):  # eager and compiled, each against its kind
            got = run(tire_forces)(*STATE, VEHICLE, tire)
            want = run(before_dispatch)(*STATE, VEHICLE, tire)
            assert [float(g) for g in got] == [float(w) for w in want]
