"""The few jaxtyping aliases used across vke_jax."""

from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

Scalar = Float[Array, ""]
ScalarLike = float | Float[ArrayLike, ""]

__all__ = ["Array", "ArrayLike", "Bool", "Float", "Int", "PRNGKeyArray", "Scalar", "ScalarLike"]
