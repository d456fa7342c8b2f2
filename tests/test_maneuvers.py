"""Manoeuvres: values, jump-side conventions, shapes, tables, and a user-defined one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vke_jax import (
    MANEUVERS,
    AbstractManeuver,
    BurckhardtParams,
    FrictionRamp,
    FrictionStep,
    SineWithDwell,
    StepSteer,
    TabulatedManeuver,
    ThesisManeuver,
    VehicleParams,
    simulate,
)


def _inputs(maneuver, times):
    """(delta, Tb, lambda) at each time, as numpy arrays."""
    d, tb, lam = jax.vmap(maneuver.inputs)(jnp.asarray(times, float))
    return np.asarray(d), np.asarray(tb), np.asarray(lam)


def test_thesis_values_and_jump_sides():
    m = ThesisManeuver()
    times = [0.0, 0.3, 0.6, np.nextafter(0.6, 1.0), 1.0, np.nextafter(1.8, 0.0), 1.8, 2.5, 3.0]
    d, tb, lam = _inputs(m, times)
    np.testing.assert_array_equal(d, [0.05] * 6 + [0.0] * 3)
    np.testing.assert_array_equal(tb, [1400.0] * 6 + [0.0] * 3)
    # "lambda = 1 for t <= 0.6 s": the sample at 0.6 s is still on the dry road.
    np.testing.assert_array_equal(lam, [1.0] * 3 + [0.3 / 0.85] * 6)
    np.testing.assert_array_equal(np.asarray(m.jump_times()), [0.6, 1.8])
    # Inputs accept Python floats too.
    assert [float(v) for v in m.inputs(0.6)] == [0.05, 1400.0, 1.0]


def test_step_steer_shows_the_stepped_value_at_the_step():
    m = StepSteer(steer_angle=0.04, t_step=0.5, torque=300.0, lam=0.7)
    d, tb, lam = _inputs(m, [0.0, np.nextafter(0.5, 0.0), 0.5, 2.0])
    np.testing.assert_array_equal(d, [0.0, 0.0, 0.04, 0.04])
    np.testing.assert_array_equal(tb, [300.0] * 4)
    np.testing.assert_array_equal(lam, [0.7] * 4)
    np.testing.assert_array_equal(np.asarray(m.jump_times()), [0.5])


def test_sine_with_dwell_shape():
    m = SineWithDwell(amplitude=0.08, frequency=0.7, dwell=0.5, t_start=0.2)
    q = 0.25 / 0.7
    start, dwell_start, dwell_end, end = 0.2, 0.2 + 3 * q, 0.2 + 3 * q + 0.5, 0.2 + 4 * q + 0.5
    np.testing.assert_allclose(np.asarray(m.jump_times()), [start, dwell_start, dwell_end, end])
    before = np.linspace(0.0, start, 20)
    dwell = np.linspace(dwell_start, dwell_end, 20)
    after = np.linspace(end, end + 2.0, 20)
    assert np.all(_inputs(m, before)[0] == 0.0)
    np.testing.assert_allclose(_inputs(m, dwell)[0], -0.08, rtol=1e-14)
    np.testing.assert_allclose(_inputs(m, after)[0], 0.0, atol=1e-15)
    # The first lobe peaks at +amplitude a quarter cycle in; the last quarter cycle returns
    # from -amplitude to zero; the signal is continuous everywhere (kinks only).
    d = _inputs(m, [start + q, dwell_end + 0.5 * q])[0]
    np.testing.assert_allclose(d, [0.08, -0.08 * np.sin(np.pi / 4)], rtol=1e-12)
    fine = np.linspace(0.0, end + 0.5, 20001)
    assert np.max(np.abs(np.diff(_inputs(m, fine)[0]))) < 2 * np.pi * 0.7 * 0.08 * 3e-4
    assert np.all(_inputs(m, fine)[1] == 0.0) and np.all(_inputs(m, fine)[2] == 1.0)


def test_friction_step_and_ramp():
    step = FrictionStep(lam_before=1.0, lam_after=0.4, t_step=1.0, steer_angle=0.03, torque=800.0)
    d, tb, lam = _inputs(step, [0.0, np.nextafter(1.0, 0.0), 1.0, 2.0])
    np.testing.assert_array_equal(lam, [1.0, 1.0, 0.4, 0.4])  # the new friction at t_step
    np.testing.assert_array_equal(d, [0.03] * 4)
    np.testing.assert_array_equal(tb, [800.0] * 4)
    ramp = FrictionRamp(lam_before=1.0, lam_after=0.4, t_start=0.8, t_end=1.6)
    lam = _inputs(ramp, [0.0, 0.8, 1.0, 1.2, 1.6, 3.0])[2]
    np.testing.assert_allclose(lam, [1.0, 1.0, 0.85, 0.7, 0.4, 0.4], rtol=1e-14)
    np.testing.assert_array_equal(np.asarray(ramp.jump_times()), [0.8, 1.6])
    with pytest.raises(ValueError, match="t_end - t_start must be > 0"):
        FrictionRamp(t_start=1.0, t_end=1.0)


def test_tabulated_zoh_and_linear():
    times = np.array([0.0, 1.0, 2.0])
    delta = np.array([0.0, 0.02, -0.01])
    Tb = np.array([0.0, 500.0, 1000.0])
    lam = np.array([1.0, 0.8, 0.5])
    zoh = TabulatedManeuver(times, delta, Tb, lam)
    queries = [-1.0, 0.0, 0.5, np.nextafter(1.0, 0.0), 1.0, 1.5, 2.0, 5.0]
    d, tb, la = _inputs(zoh, queries)
    # Held between samples; a sample at a table time shows that row; ends are held.
    np.testing.assert_array_equal(d, [0.0, 0.0, 0.0, 0.0, 0.02, 0.02, -0.01, -0.01])
    np.testing.assert_array_equal(tb, [0.0, 0.0, 0.0, 0.0, 500.0, 500.0, 1000.0, 1000.0])
    np.testing.assert_array_equal(la, [1.0, 1.0, 1.0, 1.0, 0.8, 0.8, 0.5, 0.5])
    linear = TabulatedManeuver(times, delta, Tb, lam, interpolation="linear")
    d, tb, la = _inputs(linear, [-1.0, 0.5, 1.0, 1.5, 5.0])
    np.testing.assert_allclose(d, [0.0, 0.01, 0.02, 0.005, -0.01], rtol=1e-14)
    np.testing.assert_allclose(tb, [0.0, 250.0, 500.0, 750.0, 1000.0], rtol=1e-14)
    np.testing.assert_allclose(la, [1.0, 0.9, 0.8, 0.65, 0.5], rtol=1e-14)
    np.testing.assert_array_equal(np.asarray(zoh.jump_times()), times)
    # lam defaults to a dry road.
    assert np.all(np.asarray(TabulatedManeuver(times, delta, Tb).lam) == 1.0)


def test_tabulated_bad_tables():
    t, z = np.linspace(0.0, 1.0, 3), np.zeros(3)
    with pytest.raises(ValueError, match="interpolation must be 'zoh' or 'linear'"):
        TabulatedManeuver(t, z, z, interpolation="cubic")
    # Under jaxtyping's runtime checking the shape annotation catches this first (TypeError).
    with pytest.raises((ValueError, TypeError), match="delta"):
        TabulatedManeuver(t, z[:2], z)
    with pytest.raises(ValueError, match="times must be strictly increasing"):
        TabulatedManeuver(np.array([0.0, 1.0, 1.0]), z, z)
    with pytest.raises(ValueError, match=r"TabulatedManeuver\.lam must be > 0"):
        TabulatedManeuver(t, z, z, np.array([1.0, 0.0, 1.0]))


def test_registry_names_the_concrete_manoeuvres():
    assert MANEUVERS["thesis"] is ThesisManeuver
    for cls in MANEUVERS.values():
        assert issubclass(cls, AbstractManeuver)
        m = cls()
        jumps = np.asarray(m.jump_times())
        assert jumps.ndim == 1 and np.all(np.diff(jumps) >= 0)
        assert all(np.isfinite(float(v)) for v in m.inputs(0.0))


class Slalom(AbstractManeuver):
    """A user's manoeuvre, defined outside vke_jax (as in the module docstring)."""

    amplitude: float = 0.03

    def steer(self, t):
        return self.amplitude * jnp.sin(2 * jnp.pi * 0.5 * t)

    def brake_torque(self, t):
        return jnp.zeros_like(t)

    def friction_scale(self, t):
        return jnp.ones_like(t)

    def jump_times(self):
        return jnp.zeros((0,))


def test_user_defined_manoeuvre_runs_in_simulate():
    traj = simulate(VehicleParams(), BurckhardtParams(), Slalom(), rate=100.0, duration=2.0)
    assert bool(traj.stats.success)
    assert traj.states.shape == (201, 9)
    np.testing.assert_allclose(
        np.asarray(traj.inputs[:, 0]), 0.03 * np.sin(np.pi * np.asarray(traj.ts)), atol=1e-15
    )
    vy = np.asarray(traj.states[:, 1])
    assert np.all(np.isfinite(vy)) and np.max(np.abs(vy)) > 1e-3  # it does steer the car
