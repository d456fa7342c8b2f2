"""Interval constraints on the state as information: Gaussian PDF truncation.

A physical bound (a heave within the suspension travel, a positive friction scale) is prior
knowledge the Gaussian prior cannot carry: with the thesis' P0 = 1e6 a heave of a kilometre
is as plausible as none. PDF truncation (Simon & Simon, "Constrained Kalman filtering via
density function truncation for turbofan engine health estimation", Int. J. Syst. Sci.
41(2), 2010) replaces the Gaussian, one bounded coordinate at a time, by the Gaussian with
the same first two moments as its truncation to the interval, and carries the change to the
other states through their covariance with that coordinate (the regression of x on x_i),
like a scalar measurement update:

    x <- x + P[:, i] (mu' - mu) / P_ii,
    P <- P - P[:, i] P[i, :] (1 - P_ii' / P_ii) / P_ii,

(mu', P_ii') the truncated moments. The variance of a truncated Gaussian is never larger
than the original's, so P stays positive semi-definite. A bound many sigma away changes
nothing (to rounding), so the step can run at every update: it acts while P is wide and
fades as the filter converges.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import log_ndtr

from .._checks import is_concrete
from .._types import Array, ArrayLike, Float

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def truncated_moments(
    mean: Float[ArrayLike, ""],
    var: Float[ArrayLike, ""],
    lo: Float[ArrayLike, ""],
    hi: Float[ArrayLike, ""],
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Mean and variance of N(mean, var) truncated to [lo, hi] (lo < hi; +-inf allowed).

    Evaluated in log space on the side of the interval's lower tail, so that a mean far
    outside the interval (hundreds of sigma) still gives the right limit (the bound nearest
    the mean, with a variance ~ (sigma^2 / distance)^2) instead of 0/0.
    """
    sigma = jnp.sqrt(var)
    # An infinite bound enters as a constant -inf/+inf, not as (inf - mean) / sigma, whose
    # derivative (inf) would turn the discarded branch's zero cotangent into NaN.
    lo_finite, hi_finite = jnp.isfinite(lo), jnp.isfinite(hi)
    a = jnp.where(lo_finite, (jnp.where(lo_finite, lo, 0.0) - mean) / sigma, -jnp.inf)
    b = jnp.where(hi_finite, (jnp.where(hi_finite, hi, 0.0) - mean) / sigma, jnp.inf)
    unbounded = ~lo_finite & ~hi_finite
    a, b = jnp.where(unbounded, -1.0, a), jnp.where(unbounded, 1.0, b)
    # Reflect so that the interval sits on the lower side (a + b <= 0): there log_ndtr is
    # accurate for both ends and Phi(b) - Phi(a) does not cancel. Then only a can be -inf;
    # it is replaced by min(b, 0) - 40, whose tail mass (< e^-800 of Phi(b)) is below
    # rounding, so that values and gradients stay finite. (b - 40 alone is wrong for a
    # mean more than ~37 sigma inside a one-sided bound: b > 37 there, and b - 40 cut the
    # Gaussian off at a few sigma below its mean.)
    flip = (a + b) > 0
    a, b = jnp.where(flip, -b, a), jnp.where(flip, -a, b)
    a = jnp.where(jnp.isinf(a), jnp.minimum(b, 0.0) - 40.0, a)
    log_Phi_a, log_Phi_b = log_ndtr(a), log_ndtr(b)
    log_Z = log_Phi_b + jnp.log1p(-jnp.exp(log_Phi_a - log_Phi_b))
    pa = jnp.exp(-0.5 * a**2 - _LOG_SQRT_2PI - log_Z)  # phi(a) / Z
    pb = jnp.exp(-0.5 * b**2 - _LOG_SQRT_2PI - log_Z)
    shift = pa - pb
    scale = jnp.maximum(1.0 + (a * pa - b * pb) - shift**2, 0.0)
    # The variance of the uniform on [a, b] is an upper bound the formula may exceed by
    # rounding when the interval is narrow.
    scale = jnp.minimum(scale, jnp.minimum(1.0, (b - a) ** 2 / 12.0))
    shift = jnp.where(flip, -shift, shift)
    new_mean = jnp.where(unbounded, mean, mean + sigma * shift)
    return new_mean, jnp.where(unbounded, var, var * scale)


def truncate(
    x: Float[Array, " n"],
    P: Float[Array, "n n"],
    lo: Float[ArrayLike, " n"],
    hi: Float[ArrayLike, " n"],
) -> tuple[Float[Array, " n"], Float[Array, "n n"]]:
    """Apply the interval constraints lo <= x <= hi by sequential PDF truncation.

    Args:
        x: (n,) mean. P: (n, n) covariance. lo, hi: (n,) bounds, +-inf where unbounded.

    Returns:
        (x, P) after truncating each bounded coordinate in turn (unbounded ones are no-ops).
    """
    n = x.shape[0]
    if is_concrete((lo, hi)):
        # Unbounded coordinates are no-ops: leave them out of the loop at trace time.
        bounded = [i for i in range(n) if np.isfinite(lo[i]) or np.isfinite(hi[i])]
    else:
        bounded = list(range(n))
    if not bounded:
        return x, P
    index = np.asarray(bounded)

    def one(carry, coordinate):
        x, P = carry
        i, lo_i, hi_i = coordinate
        var = P[i, i]
        safe_var = jnp.where(var > 0, var, 1.0)
        new_mean, new_var = truncated_moments(x[i], safe_var, lo_i, hi_i)
        column = P[:, i]
        x_new = x + column * (new_mean - x[i]) / safe_var
        P_new = P - jnp.outer(column, column) * ((1.0 - new_var / safe_var) / safe_var)
        P_new = 0.5 * (P_new + P_new.T)
        ok = (var > 0) & jnp.isfinite(new_mean) & jnp.isfinite(new_var)
        return (jnp.where(ok, x_new, x), jnp.where(ok, P_new, P)), None

    # A loop over the coordinates, not an unrolled sequence: XLA fuses unrolled rank-one
    # updates into one elementwise kernel that recomputes every earlier update for each
    # entry of P (in forward-mode derivatives of the ND filter ~20x the cost of the filter
    # itself), and the program holds the truncated moments once instead of once per bound.
    coordinates = (jnp.asarray(index), jnp.asarray(lo, x.dtype)[index],
                   jnp.asarray(hi, x.dtype)[index])  # fmt: skip
    (x, P), _ = jax.lax.scan(one, (x, P), coordinates)
    return x, P
