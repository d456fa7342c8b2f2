"""Slips and the combined-slip Burckhardt tire forces (thesis eqs (15)-(26), MODEL.md sec. 4).

The force law is F = mu(s)/s * Fz * [sx, sy]. The ratio mu(s)/s is 0/0 at zero slip, which
happens exactly at t = 0 on the rear axle of the thesis manoeuvre. It is evaluated here in a
form that is exact, continuous and has finite gradients at s = 0 (and at zero lateral slip):
`expm1` away from zero and its Taylor series near zero, chosen with the "double where" idiom
so that the unused branch never produces NaN gradients; the slip norm uses the same idiom.
The thesis' threshold rule (F = 0 below s = 0.001, eq (32)) is available for comparison.

`tire_forces`, the one entry point of the plant and the ND design models, picks the tire
law by the type of its `tire` argument: `BurckhardtParams` (the code above) or
`MagicFormulaParams` (`magic_formula.py`, with the slips mapped by `magic_formula_slips`).
"""

import equinox as eqx
import jax.numpy as jnp

from .._types import Array, Float, ScalarLike
from .magic_formula import MagicFormulaParams, check_magic_formula, magic_formula_forces
from .params import BurckhardtParams, VehicleParams

# Below this x = c2 s the series 1 - x/2 + x^2/6 of (1 - exp(-x))/x is used; its truncation
# error (x^3/24 < 5e-20) is far below float64 resolution.
_SERIES_BELOW = 1e-6
# The thesis' eq (32) threshold on the resultant slip.
THESIS_SLIP_THRESHOLD = 1e-3
# The single-track model lumps an axle's two wheels into one. A Magic Formula tyre's
# coefficients are those of one wheel: it carries half the axle load, the axle twice its force.
WHEELS_PER_AXLE = 2

# A tire law (one per file in `vehicle/`); `tire_forces` takes one for both axles or a
# (front, rear) pair.
TireLaw = BurckhardtParams | MagicFormulaParams
TireParams = TireLaw | tuple[TireLaw, TireLaw]


def safe_norm(a: Float[Array, "*b"], b: Float[Array, "*b"]) -> Float[Array, "*b"]:
    """Euclidean norm hypot(a, b) whose gradient is 0 (not NaN) at a = b = 0."""
    sq = a * a + b * b
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def one_minus_exp_over_x(x: Float[Array, "*b"]) -> Float[Array, "*b"]:
    """(1 - exp(-x))/x for x >= 0, exact and smooth through x = 0 (value 1, slope -1/2)."""
    small = x < _SERIES_BELOW
    x_safe = jnp.where(small, 1.0, x)
    series = 1.0 - x / 2.0 + x * x / 6.0
    return jnp.where(small, series, -jnp.expm1(-x_safe) / x_safe)


def burckhardt_mu(s: Float[Array, "*b"], tire: BurckhardtParams) -> Float[Array, "*b"]:
    """Friction coefficient mu(s) = c1 (1 - exp(-c2 s)) - c3 s, lambda = 1 (eqs (23)-(24)).

    Args:
        s: resultant slip [-], >= 0.
        tire: Burckhardt coefficients.

    Returns:
        mu, same shape as `s` [-].
    """
    # -expm1(-x), not 1 - exp(-x): the latter loses all relative precision at small slip.
    return -tire.c1 * jnp.expm1(-tire.c2 * s) - tire.c3 * s


def burckhardt_mu_over_s(s: Float[Array, "*b"], tire: BurckhardtParams) -> Float[Array, "*b"]:
    """mu(s)/s with its exact limit c1 c2 - c3 at s = 0 (eq (30)), finite gradients there."""
    return tire.c1 * tire.c2 * one_minus_exp_over_x(tire.c2 * s) - tire.c3


class AxleSlip(eqx.Module):
    """Kinematics of one axle's tire contact (thesis eqs (15)-(22)).

    Attributes:
        alpha: slip angle [rad].
        speed: contact-point speed v_i [m/s].
        sx, sy: longitudinal and lateral slip [-].
        s: resultant slip [-].
    """

    alpha: Float[Array, ""]
    speed: Float[Array, ""]
    sx: Float[Array, ""]
    sy: Float[Array, ""]
    s: Float[Array, ""]


def axle_slip(
    vx: ScalarLike, v_lat: ScalarLike, omega: ScalarLike, steer: ScalarLike, Rw: ScalarLike
) -> AxleSlip:
    """Slips of one axle, eqs (15)-(22).

    Args:
        vx: longitudinal body speed [m/s], > 0.
        v_lat: lateral speed of the axle, vy + Lf r (front) or vy - Lr r (rear) [m/s].
        omega: wheel spin rate [rad/s].
        steer: road-wheel steer angle of the axle [rad] (0 at the rear).
        Rw: wheel radius [m].

    Returns:
        The axle's `AxleSlip`.
    """
    alpha = steer - jnp.arctan(v_lat / vx)
    speed = jnp.hypot(v_lat, vx)
    rolling = Rw * omega
    sx = (rolling * jnp.cos(alpha) - speed) / speed
    sy = rolling * jnp.sin(alpha) / speed
    return AxleSlip(alpha=alpha, speed=speed, sx=sx, sy=sy, s=safe_norm(sx, sy))


def combined_slip_force(
    slip: AxleSlip,
    Fz: ScalarLike,
    lam: ScalarLike,
    tire: BurckhardtParams,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Longitudinal and lateral tire force of one axle, eqs (25)-(26).

    Args:
        slip: the axle's slips.
        Fz: normal load [N].
        lam: friction scale lambda [-] (road property; 1 on the thesis' dry road).
        tire: Burckhardt coefficients and the zero-slip rule (`tire.zero_slip`).

    Returns:
        (Fx, Fy) [N] in the wheel's frame, as the thesis defines them.
    """
    ratio = lam * burckhardt_mu_over_s(slip.s, tire) * Fz
    if tire.zero_slip == "threshold":
        ratio = jnp.where(slip.s > THESIS_SLIP_THRESHOLD, ratio, 0.0)
    return ratio * slip.sx, ratio * slip.sy


def magic_formula_slips(
    slip: AxleSlip, omega: ScalarLike, Rw: ScalarLike
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """The thesis' axle kinematics as Magic Formula inputs (kappa, alpha), ISO-W signs.

    alpha_MF = -alpha (the thesis' alpha is the wheel heading minus the velocity direction,
    ISO-W's the velocity direction minus the heading); kappa = (Rw omega - Vcx) / Vcx with
    Vcx = v cos(alpha) the contact speed along the wheel heading and the thesis' wheel
    radius Rw as the rolling radius. The thesis' Fx, Fy (wheel frame, y to the left) are
    ISO-W's, so the forces need no sign change.

    Args:
        slip: the axle's `AxleSlip`. omega: wheel spin rate [rad/s]. Rw: wheel radius [m].

    Returns:
        (kappa [-], alpha [rad]).
    """
    v_cx = slip.speed * jnp.cos(slip.alpha)
    return (Rw * omega - v_cx) / v_cx, -slip.alpha


def magic_formula_axle_force(
    slip: AxleSlip,
    omega: ScalarLike,
    Fz: ScalarLike,
    lam: ScalarLike,
    tire: MagicFormulaParams,
    Rw: ScalarLike,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(Fx, Fy) [N] of one axle with Magic Formula tyres, in the thesis' wheel frame.

    The axle's `WHEELS_PER_AXLE` wheels each carry Fz / 2 at zero camber; the road friction
    scale enters as LMUX -> lam LMUX, LMUY -> lam LMUY (the peak friction and the vertical
    shifts scale, the slip stiffnesses do not).

    Args:
        slip: the axle's slips. omega: wheel spin rate [rad/s]. Fz: axle load [N].
        lam: friction scale [-]. tire: the tyre of each wheel. Rw: wheel radius [m].
    """
    kappa, alpha = magic_formula_slips(slip, omega, Rw)
    scaled = eqx.tree_at(lambda t: (t.LMUX, t.LMUY), tire, (lam * tire.LMUX, lam * tire.LMUY))
    Fx, Fy = magic_formula_forces(kappa, alpha, 0.0, Fz / WHEELS_PER_AXLE, scaled)
    return WHEELS_PER_AXLE * Fx, WHEELS_PER_AXLE * Fy


def _axle_force(slip, omega, Fz, lam, tire, Rw):
    if isinstance(tire, MagicFormulaParams):
        return magic_formula_axle_force(slip, omega, Fz, lam, tire, Rw)
    return combined_slip_force(slip, Fz, lam, tire)


def axle_tires(tire: TireParams) -> tuple[TireLaw, TireLaw]:
    """(front, rear) tire laws of a tire argument: one law for both axles, or a pair."""
    return tuple(tire) if isinstance(tire, tuple) else (tire, tire)


def tire_forces(
    vx: ScalarLike,
    vy: ScalarLike,
    r: ScalarLike,
    omega_f: ScalarLike,
    omega_r: ScalarLike,
    delta: ScalarLike,
    Fzf: ScalarLike,
    Fzr: ScalarLike,
    lam: ScalarLike,
    vehicle: VehicleParams,
    tire: TireParams,
) -> tuple[Float[Array, ""], Float[Array, ""], Float[Array, ""], Float[Array, ""]]:
    """Tire forces of both axles (Fxf, Fyf, Fxr, Fyr) [N], eqs (15)-(26).

    The tire law is chosen by the type of `tire`: `BurckhardtParams` (the thesis' eqs
    (23)-(26)) or `MagicFormulaParams` (`magic_formula_axle_force`), one for both axles or
    a (front, rear) pair.

    Args:
        vx, vy: body velocity [m/s] (vx > 0). r: yaw rate [rad/s].
        omega_f, omega_r: wheel spin rates [rad/s]. delta: front steer angle [rad].
        Fzf, Fzr: normal loads [N]. lam: friction scale [-].
        vehicle: vehicle parameters. tire: the tire law(s).
    """
    front_tire, rear_tire = axle_tires(tire)
    front = axle_slip(vx, vy + vehicle.Lf * r, omega_f, delta, vehicle.Rw)
    rear = axle_slip(vx, vy - vehicle.Lr * r, omega_r, 0.0, vehicle.Rw)
    Fxf, Fyf = _axle_force(front, omega_f, Fzf, lam, front_tire, vehicle.Rw)
    Fxr, Fyr = _axle_force(rear, omega_r, Fzr, lam, rear_tire, vehicle.Rw)
    return Fxf, Fyf, Fxr, Fyr


def is_load_linear(tire: TireParams) -> bool:
    """Whether the forces of every axle's tire law are proportional to the normal load
    (Burckhardt's are; the Magic Formula's are not)."""
    return all(isinstance(t, BurckhardtParams) for t in axle_tires(tire))


def check_tire(tire: TireParams, vehicle: VehicleParams, *, spread: float = 0.5) -> None:
    """Raise ValueError if a Magic Formula tyre is not physical at the vehicle's wheel loads.

    Checks each axle's tyre (`check_magic_formula`) at its static wheel load (eqs (13)-(14)
    at rest, halved per wheel) times 1 - spread, 1 and 1 + spread. Burckhardt tires are
    checked on construction already.

    Args:
        tire: the tire law(s). vehicle: the vehicle. spread: relative load range [-].
    """
    p = vehicle
    static = (p.mf * p.g + p.mb * p.g * p.Lr / (p.Lf + p.Lr),
              p.mr * p.g + p.mb * p.g * p.Lf / (p.Lf + p.Lr))  # fmt: skip
    for axle, t, load in zip(("front", "rear"), axle_tires(tire), static, strict=True):
        if isinstance(t, MagicFormulaParams):
            wheel = float(load) / WHEELS_PER_AXLE
            loads = [wheel * (1 - spread), wheel, wheel * (1 + spread)]
            check_magic_formula(t, loads, where=f"for the {axle} tyre")
