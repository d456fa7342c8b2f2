"""Test configuration: float64, strict dtype promotion, and a PRNG key fixture.

Strict promotion (`jax_numpy_dtype_promotion="strict"`) makes any implicit mixing of dtypes
(e.g. an int32 array with a float64 one) an error, so that the package's arithmetic is
dtype-explicit. vke_jax passes under it; Python scalars stay weakly typed and are allowed.
"""

import os

import jax
import pytest

# Test modules that run the same configurations, so the programs one compiles serve the
# other: pytest-xdist (`--dist loadgroup`, pyproject.toml) sends a group to one worker. Every
# other module is a group of its own, as under `--dist loadfile`.
SHARED_PROGRAMS = {
    "tests/test_cli_reproduce.py": "reproduction",  # test_reproduce's SMALL reproduction
    "tests/test_reproduce.py": "reproduction",
}

# The CLI turns the persistent compilation cache on by default; tests that call `main` in
# this process must not fill the user's ~/.cache (tests of the cache clear this themselves).
os.environ.setdefault("VKE_JAX_NO_CACHE", "1")
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def key():
    """A fixed PRNG key; tests needing several split it."""
    return jax.random.key(0)


def pytest_collection_modifyitems(items):
    for item in items:
        module = item.nodeid.split("::", 1)[0]
        item.add_marker(pytest.mark.xdist_group(SHARED_PROGRAMS.get(module, module)))
