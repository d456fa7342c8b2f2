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
# The suite's own persistent cache instead, shared by the two xdist workers: many tests
# compile the same programs (one estimator at the same shapes, built in another test module
# or in the other worker), and a later compile loads the first one's executable. A clean
# clone starts it empty; VKE_JAX_TEST_CACHE_DIR=off turns it off.
_TEST_CACHE = os.environ.get(
    "VKE_JAX_TEST_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "xla")
)
if _TEST_CACHE != "off":
    from vke_jax.compilation_cache import enable_compilation_cache

    enable_compilation_cache(_TEST_CACHE, min_compile_time_s=0.1)
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def key():
    """A fixed PRNG key; tests needing several split it."""
    return jax.random.key(0)
