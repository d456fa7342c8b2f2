"""Shared test helpers. `tree_allclose` is the one place that owns comparison tolerances."""

import contextlib
import logging

import jax
import jax.numpy as jnp
import numpy as np

from vke_jax.filters.ekf import AbstractDesignModel

# Default tolerances: "equal up to float64 round-off accumulated over a computation".
RTOL = 1e-10
ATOL = 1e-12


def tree_allclose(a, b, rtol: float = RTOL, atol: float = ATOL) -> bool:
    """True when pytrees `a` and `b` have the same structure and allclose leaves.

    Leaves are compared with `|a - b| <= atol + rtol |b|` (NaNs equal NaNs). On a mismatch the
    worst leaf is printed, so a failing `assert tree_allclose(...)` shows by how much.
    """
    leaves_a, tree_a = jax.tree_util.tree_flatten(a)
    leaves_b, tree_b = jax.tree_util.tree_flatten(b)
    if tree_a != tree_b:
        print(f"tree structures differ:\n{tree_a}\n{tree_b}")
        return False
    ok = True
    for i, (x, y) in enumerate(zip(leaves_a, leaves_b, strict=True)):
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape:
            print(f"leaf {i}: shapes differ, {x.shape} vs {y.shape}")
            ok = False
            continue
        if not np.allclose(x, y, rtol=rtol, atol=atol, equal_nan=True):
            diff = np.abs(x.astype(float) - y.astype(float))
            j = np.unravel_index(np.nanargmax(diff), diff.shape) if diff.ndim else ()
            print(
                f"leaf {i}: max |a - b| = {diff[j]:.3g} at {j} (a = {x[j]!r}, b = {y[j]!r}); "
                f"rtol={rtol}, atol={atol}"
            )
            ok = False
    return ok


class ScalarModel(AbstractDesignModel):
    """One state x, measured directly (z = x), unit Q and R: subclasses give `dynamics`."""

    @property
    def state_names(self):
        return ("x",)

    @property
    def measurement_names(self):
        return ("z",)

    def measurement(self, x, u):
        return x

    def process_noise(self):
        return jnp.eye(1)

    def measurement_noise(self):
        return jnp.eye(1)


def read_csv_table(path) -> tuple[list[str], np.ndarray]:
    """(header, (rows, columns) float array) of a CSV the package wrote; empty cells are NaN."""
    import csv

    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    return rows[0], np.array([[float(v) if v else np.nan for v in r] for r in rows[1:]])


@contextlib.contextmanager
def programs_compiled(name):
    """Collects the names of the programs JAX traces and compiles (`jax.log_compiles`)."""
    names = []

    class Listen(logging.Handler):
        def emit(self, record):
            text = record.getMessage()
            if text.startswith(f"Compiling jit({name})"):
                names.append(text)

    log = logging.getLogger("jax._src.interpreters.pxla")
    handler = Listen()
    log.addHandler(handler)
    try:
        with jax.log_compiles():
            yield names
    finally:
        log.removeHandler(handler)


def small_log(rows):
    """A log of `rows` samples at 100 Hz: {column: (rows,) array}, SI units."""
    t = 0.01 * np.arange(rows)
    wave = np.sin(t)
    return {"t": t, "delta": 0.02 * wave, "omega_f": np.full(rows, 75.0),
            "omega_r": np.full(rows, 75.5), "r": 0.05 * wave, "ax": np.full(rows, -0.1),
            "ay": 1.2 * wave, "Tb": np.full(rows, 100.0)}  # fmt: skip
