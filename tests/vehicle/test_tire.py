"""Burckhardt combined-slip tire: the zero-slip ratio, gradients, scaling, options, surfaces."""

from decimal import Decimal, getcontext

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose

from vke_jax import ROAD_SURFACES, BurckhardtParams, VehicleParams
from vke_jax.vehicle.tire import (
    THESIS_SLIP_THRESHOLD,
    axle_slip,
    burckhardt_mu,
    burckhardt_mu_over_s,
    combined_slip_force,
    tire_forces,
)

TIRE = BurckhardtParams()
VEHICLE = VehicleParams()
# Slips that straddle the series/expm1 seam (c2 s = 1e-6) as well as the decades 1e-12..1e-2.
SEAM = 1e-6 / 26.0
SLIPS = np.concatenate(
    [np.logspace(-12, -2, 41), SEAM * np.array([1 - 1e-9, 1 - 1e-15, 1.0, 1 + 1e-15, 1 + 1e-9])]
)


def _reference_mu(s: float, tire=TIRE) -> Decimal:
    """mu(s) in 50-digit decimal arithmetic: no cancellation, no series."""
    getcontext().prec = 50
    c1, c2, c3, s = (Decimal(float(v)) for v in (tire.c1, tire.c2, tire.c3, s))
    return c1 * (1 - (-c2 * s).exp()) - c3 * s


@pytest.mark.parametrize("s", SLIPS)
def test_mu_over_s_matches_high_precision_reference(s):
    expected = float(_reference_mu(s) / Decimal(float(s)))
    assert float(burckhardt_mu_over_s(jnp.asarray(s), TIRE)) == pytest.approx(expected, rel=4e-16)
    assert float(burckhardt_mu(jnp.asarray(s), TIRE)) == pytest.approx(
        float(_reference_mu(s)), rel=4e-16
    )


def test_mu_over_s_limit_and_continuity_at_zero():
    limit = TIRE.c1 * TIRE.c2 - TIRE.c3  # eq (30)
    assert float(burckhardt_mu_over_s(jnp.asarray(0.0), TIRE)) == limit
    # Consecutive slips across the seam differ by no more than the function's own change.
    s = jnp.asarray(np.nextafter(SEAM, 0.0) * np.array([1.0, 1.0 + 2e-16, 1.0 + 4e-16]))
    ratio = np.asarray(burckhardt_mu_over_s(s, TIRE))
    assert np.all(np.abs(np.diff(ratio)) <= 4 * np.spacing(limit))


def test_mu_over_s_gradient_at_zero_is_the_series_slope():
    grad = jax.jit(jax.grad(burckhardt_mu_over_s))(jnp.asarray(0.0), TIRE)
    # d/ds [c1 c2 (1 - exp(-c2 s))/(c2 s)] at 0 = -c1 c2^2 / 2.
    assert float(grad) == pytest.approx(-TIRE.c1 * TIRE.c2**2 / 2, rel=1e-14)
    grads = jax.jit(jax.vmap(jax.grad(burckhardt_mu_over_s), in_axes=(0, None)))(
        jnp.asarray(SLIPS), TIRE
    )
    assert np.all(np.isfinite(np.asarray(grads)))


@jax.jit
def _forces(z):
    """Forces of the state z = [vx, vy, r, omega_f, omega_r] with delta = 0, static loads."""
    vx, vy, r, wf, wr = z
    return jnp.stack(tire_forces(vx, vy, r, wf, wr, 0.0, 3500.0, 4000.0, 1.0, VEHICLE, TIRE))


def _central_jacobian(f, z, h):
    cols = []
    for i in range(z.shape[0]):
        e = jnp.zeros_like(z).at[i].set(h * max(1.0, abs(float(z[i]))))
        cols.append((f(z + e) - f(z - e)) / (2 * e[i]))
    return jnp.stack(cols, axis=-1)


FREE_ROLLING = jnp.array([25.0, 0.0, 0.0, 25.0 / 0.33, 25.0 / 0.33])  # s = 0 on both axles
BRAKING_STRAIGHT = jnp.array([25.0, 0.0, 0.0, 70.0, 72.0])  # sy = 0, sx < 0


@pytest.mark.parametrize("z", [FREE_ROLLING, BRAKING_STRAIGHT], ids=["s=0", "sy=0"])
def test_force_jacobian_finite_and_matches_central_differences(z):
    jac_fwd = jax.jit(jax.jacfwd(_forces))(z)
    jac_rev = jax.jit(jax.jacrev(_forces))(z)
    assert np.all(np.isfinite(np.asarray(jac_fwd))) and np.all(np.isfinite(np.asarray(jac_rev)))
    assert tree_allclose(jac_fwd, jac_rev)
    # At s = 0 the force has an |s| sx term, so central differences are only first-order
    # accurate there (error ~ c2/2 * slip step): hence the small step.
    assert tree_allclose(jac_fwd, _central_jacobian(_forces, z, 1e-8), rtol=1e-6, atol=1e-3)


def test_zero_slip_gives_zero_force():
    assert np.all(np.asarray(_forces(FREE_ROLLING)) == 0.0)


def test_forces_scale_linearly_with_lambda_and_load():
    slip = axle_slip(25.0, 0.7, 70.0, 0.05, 0.33)
    base = jnp.stack(combined_slip_force(slip, 3500.0, 0.8, TIRE))
    assert np.all(np.abs(np.asarray(base)) > 0)
    for factor in (0.25, 0.5, 1.7):
        by_lam = jnp.stack(combined_slip_force(slip, 3500.0, 0.8 * factor, TIRE))
        by_load = jnp.stack(combined_slip_force(slip, 3500.0 * factor, 0.8, TIRE))
        assert tree_allclose(by_lam, factor * base, rtol=1e-14, atol=0.0)
        assert tree_allclose(by_load, factor * base, rtol=1e-14, atol=0.0)


def test_threshold_rule_jumps_and_exact_is_default():
    assert BurckhardtParams().zero_slip == "exact"
    threshold = BurckhardtParams(zero_slip="threshold")
    Rw, vx = 0.33, 25.0

    def fx(s, tire):  # pure longitudinal slip sx = -s (braking)
        slip = axle_slip(vx, 0.0, vx * (1 - s) / Rw, 0.0, Rw)
        return float(combined_slip_force(slip, 3500.0, 1.0, tire)[0])

    below, above = 0.999 * THESIS_SLIP_THRESHOLD, 1.001 * THESIS_SLIP_THRESHOLD
    assert fx(below, threshold) == 0.0
    assert fx(below, TIRE) < -80.0  # ~ -(c1 c2 - c3) Fz s = -90 N
    assert fx(above, threshold) == pytest.approx(fx(above, TIRE), rel=1e-12)
    # The exact rule is continuous through the threshold, the thesis rule jumps by ~90 N.
    assert abs(fx(above, TIRE) - fx(below, TIRE)) < 0.5
    assert abs(fx(above, threshold) - fx(below, threshold)) > 80.0


def test_road_surfaces_are_valid():
    assert ROAD_SURFACES["thesis"] == BurckhardtParams(1.0, 26.0, 0.25)
    s = jnp.linspace(0.0, 1.0, 100001)
    for name, tire in ROAD_SURFACES.items():
        assert isinstance(tire, BurckhardtParams) and tire.zero_slip == "exact", name
        assert tire.c1 > 0 and tire.c2 > 0 and tire.c3 >= 0, name
        assert tire.c1 * tire.c2 - tire.c3 > 0, name  # friction rises from zero slip
        mu = np.asarray(burckhardt_mu(s, tire))
        peak = int(np.argmax(mu))
        assert 0.0 < s[peak] < 0.5 and 0.04 < mu[peak] < 1.3, name
        # The analytic peak s* = ln(c1 c2 / c3) / c2.
        s_star = np.log(tire.c1 * tire.c2 / tire.c3) / tire.c2
        assert float(s[peak]) == pytest.approx(s_star, abs=2e-5), name
    thesis_peak = float(np.max(np.asarray(burckhardt_mu(s, ROAD_SURFACES["thesis"]))))
    assert thesis_peak == pytest.approx(0.946, abs=1e-3)  # MODEL.md section 9: "about 0.95"
