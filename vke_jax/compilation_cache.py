"""The persistent XLA compilation cache: on by default in the `vke` CLI, opt-in in Python.

Compiling the filters dominates a short run on a CPU (the ND gradient program takes one to
two minutes on 2 cores); JAX can keep compiled executables on disk and load them in a new
process. JAX does not keep the tracing and lowering (tens of seconds for the ND gradient), and
programs with host callbacks are never written: the package's compiled pipelines have none
(failures come back as result flags that the host checks after the run). The package's
largest programs also keep their traced form beside it (`exported_programs`), so a later
process skips tracing them as well.

The CLI (`cli_compilation_cache`) uses `default_cache_dir()` unless `--no-compile-cache`
is given or `VKE_JAX_NO_CACHE=1` is set; in Python, call `enable_compilation_cache()`.
"""

import logging
import os
import re
import warnings

import jax

from . import exported_programs

CACHE_ENV = "VKE_JAX_CACHE_DIR"
NO_CACHE_ENV = "VKE_JAX_NO_CACHE"


def default_cache_dir() -> str:
    """$VKE_JAX_CACHE_DIR, else ~/.cache/vke_jax/xla (under $XDG_CACHE_HOME when set)."""
    if os.environ.get(CACHE_ENV):
        return os.environ[CACHE_ENV]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "vke_jax", "xla")


def enable_compilation_cache(
    directory: str | None = None, min_compile_time_s: float = 0.0, *, keep_traced: bool = True
) -> str:
    """Store compiled XLA programs in `directory` and reuse them in later processes.

    Args:
        directory: cache folder (created); default `default_cache_dir()`.
        min_compile_time_s: only programs that took at least this long to compile are
            stored [s], >= 0. The default 0 stores every program. JAX's own default is 1 s,
            but a warm `vke reproduce` then still compiles about 110 small eager
            operations at ~30 ms each. Loading them from the cache is cheaper: 12.7 s
            instead of 15.3 s on the 2-core box, for 1.3 MB of cache.
        keep_traced: also keep the package's large programs traced and lowered, in
            `directory/traced` (`vke_jax.exported_programs`), so a later process skips
            their tracing too (the thesis reproduction's program: 5-8 s).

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
    traced = os.path.join(directory, "traced") if keep_traced else None
    try:
        exported_programs.set_directory(traced)
    except OSError as err:  # the compiled programs are still kept; only tracing repeats
        exported_programs.set_directory(None)
        warnings.warn(f"traced programs not kept: {err}", stacklevel=2)
    return directory


def cli_compilation_cache(disabled: bool = False) -> str | None:
    """Turn on the persistent cache for a `vke` command unless told not to.

    Off with `disabled` (`--no-compile-cache`) or with the environment variable
    `VKE_JAX_NO_CACHE` set to anything but "" or "0". A folder that cannot be created
    leaves the cache off with a warning (the command still runs, compiling as usual).

    Args:
        disabled: the command's `--no-compile-cache`.

    Returns:
        The cache directory, or None when the cache stays off.

    Example:
        >>> cli_compilation_cache(disabled=True) is None
        True
    """
    if disabled or os.environ.get(NO_CACHE_ENV, "") not in ("", "0"):
        return None
    try:
        return enable_compilation_cache()
    except OSError as err:
        warnings.warn(
            f"persistent compilation cache off: {err}. Set {CACHE_ENV} to a writable folder, "
            f"or {NO_CACHE_ENV}=1 to silence this.",
            stacklevel=2,
        )
        return None


# What JAX's compiler logs (at DEBUG) about the persistent cache, by event.
_CACHE_EVENTS = {
    "hit": re.compile("Persistent compilation cache hit for '([^']+)'"),
    "miss": re.compile("PERSISTENT COMPILATION CACHE MISS for '([^']+)'"),
    "callbacks": re.compile(
        "Not writing persistent cache entry for '([^']+)' because it uses host callbacks"
    ),
}


def watch_cache_events() -> dict[str, list[str]]:
    """Record the persistent cache's events in this process from now on.

    Returns:
        {"hit": [...], "miss": [...], "callbacks": [...]}: the names of the compiled
        modules (e.g. "jit_monte_carlo_chunk") loaded from the cache, compiled because
        they were not in it, and left out of it for holding host callbacks; the lists
        grow as programs compile.

    Example:
        >>> sorted(watch_cache_events())
        ['callbacks', 'hit', 'miss']
    """
    seen: dict[str, list[str]] = {kind: [] for kind in _CACHE_EVENTS}

    class _Listen(logging.Handler):
        def emit(self, record):
            text = record.getMessage()
            for kind, pattern in _CACHE_EVENTS.items():
                if m := pattern.match(text):
                    seen[kind].append(m.group(1))

    log = logging.getLogger("jax._src.compiler")
    log.setLevel(logging.DEBUG)
    log.addHandler(_Listen())
    return seen
