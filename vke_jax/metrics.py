"""Error metrics of estimates against the simulator's truth."""

import jax.numpy as jnp

from ._types import Array, Bool, Float


def window_mask(ts: Float[Array, " T"], window: tuple[float, float]) -> Bool[Array, " T"]:
    """True for the samples with window[0] <= t <= window[1]."""
    return (ts >= window[0]) & (ts <= window[1])


def rmse(
    estimate: Float[Array, "T k"], truth: Float[Array, "T k"], mask: Bool[Array, " T"]
) -> Float[Array, " k"]:
    """Root-mean-square error per column over the samples where `mask` is True.

    Args:
        estimate, truth: (T, k) in the quantities' own units.
        mask: (T,) samples to include.

    Returns:
        (k,) RMSE in the same units.
    """
    w = mask.astype(estimate.dtype)[:, None]
    return jnp.sqrt(jnp.sum(w * (estimate - truth) ** 2, axis=0) / jnp.sum(w))
