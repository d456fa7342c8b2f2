"""Loop carries batched from the start under `jax.vmap`: fewer rounds to trace a loop.

`lax.scan` finds which of its carries are batched by a fixed point: it batches the whole
loop body once per round until the carries' pattern holds. A filter's prior shared by the
batch (x0, P0 of one offset) under batched measurements takes several rounds, each a trace
of the whole step. The posterior depends on every input, so starting those carries batched
settles the fixed point in one round. To trace and lower the ND filter program vmapped over
16 seeds took 3.8-4.2 s before and 3.2-3.3 s after (2026-12-24), with the same numbers.
(The continuous-time mode's diffrax loop, its y0 batched so, traced no faster.)
"""

import jax
import jax.numpy as jnp

from ._checks import is_concrete, is_key_array


def batched_like(values, inputs):
    """`values` with each array batched wherever (under `jax.vmap`) an array in `inputs` is.

    The values are the same: each is selected on a constant False that is batched as the
    inputs are, and XLA folds the select away. Outside a trace (no tracer in `inputs`) the
    values are returned as they are.

    Args:
        values: a pytree of arrays (any shapes and dtypes).
        inputs: a pytree whose arrays decide the batching (e.g. the model and the record).

    Returns:
        `values`, the same shapes, dtypes and numbers.

    Example:
        >>> import jax, jax.numpy as jnp
        >>> x0 = jnp.array([1.0, 2.0])
        >>> jax.vmap(lambda z: batched_like(x0, z) + 0 * z)(jnp.ones(3)).tolist()
        [[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]]
    """
    if is_concrete(inputs):
        return values
    never = jnp.zeros((), bool)
    for leaf in jax.tree.leaves(inputs):
        if isinstance(leaf, jax.Array) and leaf.size and not is_key_array(leaf):
            first = jnp.ravel(leaf)[0]
            never = never & (first == first)  # False, batched if the leaf is
    return jax.tree.map(lambda v: jnp.where(never, jnp.zeros_like(v), v), values)
