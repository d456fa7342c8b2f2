"""Input checks that run before any work, on concrete (non-traced) values only.

Under `jit`/`vmap` the leaves are tracers and cannot be inspected in Python; those cases are
checked inside the computation with `eqx.error_if` where it matters.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._types import Array, ArrayLike, Float


def is_key_array(leaf) -> bool:
    """Whether leaf is an array of typed PRNG keys (`jax.random.key`)."""
    return isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def is_concrete(value) -> bool:
    """True when `value` holds data that Python can inspect (not a tracer)."""
    leaves = jax.tree_util.tree_leaves(value)
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def check_positive(name: str, value, *, what: str = "", allow_zero: bool = False) -> None:
    """Raise ValueError unless every entry of a concrete `value` is finite and > 0 (>= 0)."""
    if not is_concrete(value):
        return
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}. {what}".strip())
    if not np.all(arr >= 0 if allow_zero else arr > 0):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be {bound}, got {value!r}. {what}".strip())


def check_finite(name: str, value, *, what: str = "") -> None:
    """Raise ValueError if a concrete `value` contains NaN or inf."""
    if not is_concrete(value):
        return
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))
        first = tuple(int(i) for i in bad[0]) if bad.size else ()
        raise ValueError(f"{name} contains NaN or inf (first at index {first}). {what}".strip())


def check_covariance(name: str, matrix, *, definite: bool = True) -> None:
    """Raise ValueError unless a concrete square `matrix` is symmetric positive (semi)definite.

    Args:
        name: how the message names the matrix ("P0", "Q", "R").
        matrix: shape (n, n).
        definite: require positive definite (True) or only positive semidefinite (False).
    """
    if not is_concrete(matrix):
        return
    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {m.shape}.")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} contains NaN or inf.")
    scale = max(1.0, float(np.abs(m).max()))
    if not np.allclose(m, m.T, rtol=1e-10, atol=1e-12 * scale):
        raise ValueError(f"{name} must be symmetric.")
    smallest = float(np.linalg.eigvalsh(m).min())
    if definite and smallest <= 0:
        raise ValueError(
            f"{name} must be positive definite; its smallest eigenvalue is {smallest:.3g}."
        )
    if not definite and smallest < -1e-12 * scale:
        raise ValueError(
            f"{name} must be positive semidefinite; its smallest eigenvalue is {smallest:.3g}."
        )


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


def as_noise_density(
    Q: Float[ArrayLike, "..."] | float | list | tuple, dim: int, name: str = "Q"
) -> Float[Array, "n n"]:
    """A process-noise density from a scalar (times I(dim)), a (dim,) diagonal or a
    (dim, dim) matrix, checked positive semidefinite when its values are concrete (a scalar
    is taken as given)."""
    Q = jnp.asarray(Q, float)
    return Q * jnp.eye(dim) if Q.ndim == 0 else as_covariance(Q, dim, name, definite=False)


def check_increasing(
    name: str,
    t,
    *,
    previous: float | None = None,
    message=None,
) -> None:
    """Raise ValueError at the first time of a concrete `t` that is not after the one before.

    One rule for sample times everywhere (the filter core, the plant, the log reader): the
    times must be strictly increasing; a log read in blocks passes the last time of the
    previous block as `previous`.

    Args:
        name: how the default message names the times ("ts").
        t: (T,) times [s]; NaN compares as not increasing (check finiteness first for a
            clearer message).
        previous: the time just before t[0] [s], or None (t[0] is then not checked).
        message: `message(i, t_i, t_before)` -> the error text for the first offending
            index i into `t` (Python floats); default "{name} must be strictly increasing;
            sample {i} (t = {t_i}) is not."
    """
    if not is_concrete(t):
        return
    arr = np.asarray(t, dtype=float).reshape(-1)
    before = arr[:-1] if previous is None else np.concatenate([[float(previous)], arr[:-1]])
    later = arr[1:] if previous is None else arr
    bad = np.flatnonzero(~(later > before))
    if not bad.size:
        return
    j = int(bad[0])
    i = j + (1 if previous is None else 0)
    t_i, t_before = float(arr[i]), float(before[j])
    if message is None:
        raise ValueError(f"{name} must be strictly increasing; sample {i} (t = {t_i}) is not.")
    raise ValueError(message(i, t_i, t_before))
