"""Body, wheel and suspension equations and normal loads (thesis eqs (1)-(7), (11)-(14)).

These functions are shared by the true plant and by the nonlinear deterministic filter's
design model, so the physics exists once. Forces are (Fxf, Fyf, Fxr, Fyr) in the wheel
frames of the thesis; the front ones are rotated by the steer angle delta.
"""

import jax.numpy as jnp

from .._types import Array, Float, ScalarLike
from .params import VehicleParams


def suspension_forces(
    zs: ScalarLike,
    theta: ScalarLike,
    zs_dot: ScalarLike,
    theta_dot: ScalarLike,
    vehicle: VehicleParams,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Front and rear suspension forces Sf, Sr [N] (the bracketed terms of eqs (6)-(7)).

    Args:
        zs: heave [m], positive up. theta: pitch [rad]. zs_dot [m/s], theta_dot [rad/s].
    """
    p = vehicle
    Sf = p.Ksf * (zs + p.Lf * theta) + p.Bsf * (zs_dot + p.Lf * theta_dot)
    Sr = p.Ksr * (zs - p.Lr * theta) + p.Bsr * (zs_dot - p.Lr * theta_dot)
    return jnp.asarray(Sf), jnp.asarray(Sr)


def normal_loads(
    Sf: ScalarLike, Sr: ScalarLike, vehicle: VehicleParams
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Front and rear normal loads Fzf, Fzr [N], eqs (13)-(14)."""
    p = vehicle
    Fzf = -Sf + p.mf * p.g + p.mb * p.g * p.Lr / (p.Lf + p.Lr)
    Fzr = -Sr + p.mr * p.g + p.mb * p.g * p.Lf / (p.Lf + p.Lr)
    return jnp.asarray(Fzf), jnp.asarray(Fzr)


def planar_accelerations(
    vx: ScalarLike,
    vy: ScalarLike,
    r: ScalarLike,
    delta: ScalarLike,
    forces: tuple,
    vehicle: VehicleParams,
) -> tuple[
    Float[Array, ""], Float[Array, ""], Float[Array, ""], Float[Array, ""], Float[Array, ""]
]:
    """Planar body motion, eqs (1)-(3) (eq (2) corrected) and the sensed accelerations.

    Args:
        vx, vy: body velocity [m/s]. r: yaw rate [rad/s]. delta: steer angle [rad].
        forces: (Fxf, Fyf, Fxr, Fyr) [N].

    Returns:
        (vx_dot, vy_dot, r_dot, ax, ay): [m/s^2], [m/s^2], [rad/s^2], and the accelerations an
        accelerometer at the CG senses, ax = vx_dot - r vy, ay = vy_dot + r vx (eqs (11)-(12))
        [m/s^2].
    """
    p = vehicle
    Fxf, Fyf, Fxr, Fyr = forces
    c, s = jnp.cos(delta), jnp.sin(delta)
    ax = (Fxf * c - Fyf * s + Fxr) / p.m
    ay = (Fyf * c + Fxf * s + Fyr) / p.m
    vx_dot = ax + r * vy
    vy_dot = ay - r * vx
    r_dot = (p.Lf * (Fxf * s + Fyf * c) - p.Lr * Fyr) / p.Iz
    return vx_dot, vy_dot, r_dot, ax, ay


def wheel_accelerations(
    Fxf: ScalarLike, Fxr: ScalarLike, Tb: ScalarLike, vehicle: VehicleParams
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Wheel spin accelerations, eqs (4)-(5) [rad/s^2]. Tb: total brake torque [N m], >= 0."""
    p = vehicle
    wf_dot = (-p.Rw * Fxf - p.Kb * Tb) / p.Iw
    wr_dot = (-p.Rw * Fxr - (1.0 - p.Kb) * Tb) / p.Iw
    return jnp.asarray(wf_dot), jnp.asarray(wr_dot)


def heave_pitch_accelerations(
    Sf: ScalarLike,
    Sr: ScalarLike,
    delta: ScalarLike,
    forces: tuple,
    vehicle: VehicleParams,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Heave and pitch accelerations zs_ddot [m/s^2], theta_ddot [rad/s^2], eqs (6)-(7).

    With `vehicle.pitch_model == "thesis"` eq (7) is used as printed: braking (Fx < 0) pitches
    theta positive, which lifts load off the front axle. "textbook" flips the sign of the
    tire-force pitching moment, so braking loads the front axle (MODEL.md section 3).
    """
    p = vehicle
    Fxf, Fyf, Fxr, _ = forces
    tire_moment = (
        -(p.hf + p.Rw) * Fxf * jnp.cos(delta)
        + (p.hf + p.Rw) * Fyf * jnp.sin(delta)
        - (p.hr + p.Rw) * Fxr
    )
    if p.pitch_model == "textbook":
        tire_moment = -tire_moment
    zs_ddot = (-Sf - Sr) / p.mb
    theta_ddot = (tire_moment - p.Lf * Sf + p.Lr * Sr) / p.Ip
    return jnp.asarray(zs_ddot), jnp.asarray(theta_ddot)
