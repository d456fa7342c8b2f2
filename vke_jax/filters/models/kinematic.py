"""The zero-slip kinematic estimator, thesis eq (43)."""

import jax.numpy as jnp

from ..._types import Array, Float
from ...vehicle.params import VehicleParams


def kinematic_estimate(
    delta: Float[Array, " T"],
    omega_f: Float[Array, " T"],
    omega_r: Float[Array, " T"],
    r: Float[Array, " T"],
    vehicle: VehicleParams | None = None,
) -> Float[Array, "T 2"]:
    """[vx, vy] from wheel speeds and yaw rate assuming zero slip, eq (43).

    vx = Rw (omega_f cos delta + omega_r)/2, vy = (Rw omega_f sin delta - Lf r + Lr r)/2.

    Args:
        delta: steer angle [rad]. omega_f, omega_r: wheel speeds [rad/s]. r: yaw rate [rad/s].
        vehicle: parameters (Rw, Lf, Lr).

    Returns:
        (T, 2) estimates [vx, vy] [m/s].
    """
    p = VehicleParams() if vehicle is None else vehicle
    vx = p.Rw * (omega_f * jnp.cos(delta) + omega_r) / 2.0
    vy = (p.Rw * omega_f * jnp.sin(delta) - p.Lf * r + p.Lr * r) / 2.0
    return jnp.stack([vx, vy], axis=-1)
