"""Sensors: z = [r, omega_f, omega_r, ax, ay] + n (thesis eqs (10)-(12), MODEL.md sec. 6).

The noise n is white Gaussian with per-sample covariance R0 (default
diag(1e-5, 0.1, 0.1, 0.01, 0.01) in [rad^2/s^2, rad^2/s^2, rad^2/s^2, m^2/s^4, m^2/s^4]).
It is drawn from an explicit `jax.random` key, so a batch of seeds is a `vmap`. The sample
rate is the rate of the trajectory (`simulate(..., rate=...)`).
"""

import jax
import jax.numpy as jnp

from .._checks import as_covariance
from .._linalg import cholesky_unrolled
from .._types import Array, ArrayLike, Float, Key, PRNGKeyArray
from .params import DEFAULT_R0
from .plant import Trajectory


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


@jax.jit
def sample_sensors_per_seed(traj: Trajectory, keys: Key[Array, " S"]) -> Float[Array, "S T 5"]:
    """`sample_sensors` (default R0) for each of S keys, in one compiled program.

    The same numbers as S calls of `sample_sensors`. Drawn once for a batch of records and
    passed to the filters' programs, the PRNG's unrolled rounds are compiled once, not into
    every filter program (about a fifth of the ND filter program's code).

    Args:
        traj: a simulated trajectory (T samples).
        keys: (S,) typed PRNG keys (`jax.random.key`), one per seed.

    Returns:
        (S, T, 5) measurements [rad/s, rad/s, rad/s, m/s^2, m/s^2].

    Example:
        >>> import jax
        >>> keys = jax.vmap(jax.random.key)(jax.numpy.arange(2))
        >>> sample_sensors_per_seed(traj, keys).shape  # doctest: +SKIP
        (2, 3001, 5)
    """
    return jax.vmap(lambda key: sample_sensors(traj, key=key))(keys)


def check_smoothing_width(width: int) -> None:
    """Raise ValueError unless `width` is an odd positive int (samples averaged)."""
    if not isinstance(width, int) or width < 1 or width % 2 == 0:
        raise ValueError(f"width must be an odd positive number of samples, got {width!r}.")


def smooth_wheel_speeds(z: Float[ArrayLike, "... T 5"], width: int) -> Float[Array, "... T 5"]:
    """The sensor record with its wheel speeds (columns 1, 2) as centred moving averages.

    The ND filter takes the measured wheel speeds as inputs: their noise enters the slip and
    so the tire forces, and a likelihood over such errors in the inputs prefers a flatter
    friction curve than the true one (less sensitivity to the noise). Averaging over `width`
    samples divides the white noise's variance by `width`; it is zero-phase (non-causal), so
    it suits offline work on a whole record (tuning), not a running filter. Edge samples
    repeat the first/last value.

    Args:
        z: (..., T, 5) records [r, omega_f, omega_r, ax, ay].
        width: odd number of samples averaged (1 leaves z as it is).

    Returns:
        (..., T, 5): z with columns 1 and 2 smoothed.
    """
    check_smoothing_width(width)
    z = jnp.asarray(z, float)
    if z.ndim < 2 or z.shape[-1] != 5 or z.shape[-2] < width:
        raise ValueError(f"z must be (..., T, 5) with T >= width={width}, got {z.shape}.")
    if width == 1:
        return z
    pad = width // 2
    w = z[..., 1:3]
    padded = jnp.concatenate(
        [jnp.repeat(w[..., :1, :], pad, axis=-2), w, jnp.repeat(w[..., -1:, :], pad, axis=-2)],
        axis=-2,
    )
    csum = jnp.cumsum(padded, axis=-2)
    csum = jnp.concatenate([jnp.zeros_like(csum[..., :1, :]), csum], axis=-2)
    mean = (csum[..., width:, :] - csum[..., :-width, :]) / width
    return z.at[..., 1:3].set(mean)
