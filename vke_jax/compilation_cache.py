"""Opt-in persistent XLA compilation cache, for notebooks and repeated CLI runs.

Compiling the filters dominates a short run on a CPU (the ND gradient program takes one to
two minutes on 2 cores); JAX can keep compiled executables on disk and load them in a new
process. Tracing and lowering are not cached (tens of seconds for the ND gradient), and
programs with host callbacks (the plant's input check) are never written.
"""

import os

import jax

CACHE_ENV = "VKE_JAX_CACHE_DIR"


def default_cache_dir() -> str:
    """$VKE_JAX_CACHE_DIR, else ~/.cache/vke_jax/xla (under $XDG_CACHE_HOME when set)."""
    if os.environ.get(CACHE_ENV):
        return os.environ[CACHE_ENV]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "vke_jax", "xla")


def enable_compilation_cache(directory: str | None = None, min_compile_time_s: float = 1.0) -> str:
    """Store compiled XLA programs in `directory` and reuse them in later processes.

    Args:
        directory: cache folder (created); default `default_cache_dir()`.
        min_compile_time_s: only programs that took at least this long to compile are
            stored [s], >= 0 (small ones are faster to recompile than to look up).

    Returns:
        The cache directory.

    Raises:
        ValueError: a negative `min_compile_time_s`.
    """
    if not min_compile_time_s >= 0:
        raise ValueError(f"min_compile_time_s must be >= 0, got {min_compile_time_s}.")
    directory = default_cache_dir() if directory is None else directory
    os.makedirs(directory, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return directory
