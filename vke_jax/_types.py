"""The few jaxtyping aliases used across vke_jax."""

from jaxtyping import Array, ArrayLike, Bool, Float, Int, Key, PRNGKeyArray

Scalar = Float[Array, ""]
# Python ints are accepted wherever a float is (beartype does not apply the int -> float
# "numeric tower" of PEP 484 by default, so `rate=200` would otherwise be rejected).
RealLike = float | int
ScalarLike = float | int | Float[ArrayLike, ""]

__all__ = [
    "Array",
    "ArrayLike",
    "Bool",
    "Float",
    "Int",
    "Key",
    "PRNGKeyArray",
    "RealLike",
    "Scalar",
    "ScalarLike",
]
