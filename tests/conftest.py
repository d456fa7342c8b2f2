"""Test configuration: float64, strict dtype promotion, and a PRNG key fixture.

Strict promotion (`jax_numpy_dtype_promotion="strict"`) makes any implicit mixing of dtypes
(e.g. an int32 array with a float64 one) an error, so that the package's arithmetic is
dtype-explicit. vke_jax passes under it; Python scalars stay weakly typed and are allowed.
"""

import os

import jax
import pytest

# The CLI turns the persistent compilation cache on by default; tests that call `main` in
# this process must not fill the user's ~/.cache (tests of the cache clear this themselves).
os.environ.setdefault("VKE_JAX_NO_CACHE", "1")
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def key():
    """A fixed PRNG key; tests needing several split it."""
    return jax.random.key(0)
