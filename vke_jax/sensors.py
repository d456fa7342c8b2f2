"""Sensors: z = [r, omega_f, omega_r, ax, ay] + n (thesis eqs (10)-(12), MODEL.md sec. 6).

The noise n is white Gaussian with per-sample covariance R0 (default
diag(1e-5, 0.1, 0.1, 0.01, 0.01) in [rad^2/s^2, rad^2/s^2, rad^2/s^2, m^2/s^4, m^2/s^4]).
It is drawn from an explicit `jax.random` key, so a batch of seeds is a `vmap`. The sample
rate is the rate of the trajectory (`simulate(..., rate=...)`).
"""

import jax
import jax.numpy as jnp

from ._checks import check_covariance
from ._linalg import cholesky_unrolled
from ._types import Array, ArrayLike, Float, PRNGKeyArray
from .vehicle.plant import Trajectory

SENSOR_NAMES = ("r", "omega_f", "omega_r", "ax", "ay")
DEFAULT_R0 = (1e-5, 0.1, 0.1, 0.01, 0.01)


def as_covariance(
    R: Float[ArrayLike, "..."] | tuple, dim: int, name: str, *, definite: bool = True
) -> Float[Array, "n n"]:
    """A covariance from a (dim,) diagonal or a (dim, dim) matrix, checked positive
    definite (or semidefinite with `definite=False`) when its values are concrete."""
    R = jnp.asarray(R, float)
    if R.shape == (dim,):
        R = jnp.diag(R)
    if R.shape != (dim, dim):
        raise ValueError(f"{name} must have shape ({dim},) or ({dim}, {dim}), got {R.shape}.")
    check_covariance(name, R, definite=definite)
    return R


def true_measurements(traj: Trajectory) -> Float[Array, "T 5"]:
    """Noise-free sensor signals [r, omega_f, omega_r, ax, ay] along a trajectory."""
    return jnp.concatenate([traj.states[:, 2:5], traj.accelerations], axis=-1)


def sample_sensors(
    traj: Trajectory, *, key: PRNGKeyArray, R0: Float[ArrayLike, "..."] | tuple = DEFAULT_R0
) -> Float[Array, "T 5"]:
    """Noisy measurements z = [r, omega_f, omega_r, ax, ay] + n at the trajectory's times.

    Args:
        traj: a simulated trajectory.
        key: PRNG key for the noise.
        R0: per-sample noise covariance, (5,) diagonal or (5, 5), positive definite.

    Returns:
        (T, 5) measurements [rad/s, rad/s, rad/s, m/s^2, m/s^2].

    Example:
        >>> import jax
        >>> z = sample_sensors(traj, key=jax.random.key(0))  # doctest: +SKIP
    """
    R0 = as_covariance(R0, 5, "R0")
    clean = true_measurements(traj)
    # Unrolled, not LAPACK: concurrent LAPACK calls in one batched program can deadlock
    # on the CPU thread pool (see `_linalg`).
    chol = cholesky_unrolled(R0)
    noise = jax.random.normal(key, clean.shape, dtype=clean.dtype) @ chol.T
    return clean + noise
