"""Step statistics of an adaptive diffrax solve (the thesis' Table 3), extracted once.

Both adaptive solves of the package report them: the plant's `simulate` (`SolverStats`) and
the continuous-time filter (`filters.continuous.ContinuousStats`). The filter core may not
import the plant (which imports the simulator), so the shared piece lives here.
"""

import contextlib

import diffrax
import equinox as eqx
import jax.numpy as jnp

from ._types import Array, Bool, Float, Int


def step_time(t, y, args):
    """The time of a step's end: what `save_at` records for each accepted step [s]."""
    # Module-level (not a lambda): diffeqsolve's jit cache keys on it, and a fresh lambda
    # per call would recompile every un-jitted solve.
    return t


def save_at(ts: Float[Array, " T"], *, record_steps: bool) -> diffrax.SaveAt:
    """Save the solution at the times ts (subsolution 0) and, with `record_steps`, the end
    time of every accepted step (subsolution 1, what `solve_statistics` reads).

    Args:
        ts: (T,) output times [s]. record_steps: also record the step ends (costs the
            solver's `max_steps` floats of memory per run).
    """
    subs = [diffrax.SubSaveAt(ts=ts)]
    if record_steps:
        subs.append(diffrax.SubSaveAt(steps=True, fn=step_time))
    return diffrax.SaveAt(subs=subs)


class SolveStatistics(eqx.Module):
    """Step statistics and outcome of one adaptive solve (cf. the thesis' Table 3), as
    `solve_statistics` extracts them from a diffrax solution.

    Attributes:
        num_steps: () steps attempted. num_accepted, num_rejected: () accepted / rejected.
        min_step: () smallest accepted step [s] (NaN when the steps were not recorded).
        mean_step: () mean accepted step [s].
        t_end: () the time the solve reached [s] (without recorded steps: t1 on success,
            else NaN).
        success: () whether the solve reached t1.
        result: () diffrax's result code (0 = success).
    """

    num_steps: Int[Array, ""]
    num_accepted: Int[Array, ""]
    num_rejected: Int[Array, ""]
    min_step: Float[Array, ""]
    mean_step: Float[Array, ""]
    t_end: Float[Array, ""]
    success: Bool[Array, ""]
    result: Int[Array, ""]


def solve_statistics(
    sol: diffrax.Solution,
    t0: Float[Array, ""],
    t1: Float[Array, ""],
    *,
    record_steps: bool,
    skip_slivers: bool = False,
    mean_over_t1: bool = False,
) -> SolveStatistics:
    """The step statistics of a solve saved with `save_at(ts, record_steps=...)`.

    Args:
        sol: the diffrax solution (`sol.ys[1]` holds the step ends when recorded).
        t0, t1: the solve's start and end times [s].
        record_steps: whether the step ends were recorded (else `min_step` is NaN).
        skip_slivers: leave out of `min_step` the steps of a few ulp of t that a step
            clipped a hair before a jump time leaves (rounding, not the solver's choice).
        mean_over_t1: the mean step over the requested interval, (t1 - t0) / num_accepted,
            rather than over the reached one, (t_end - t0) / num_accepted.

    Returns:
        A `SolveStatistics`.
    """
    num_accepted = sol.stats["num_accepted_steps"]
    success = sol.result == diffrax.RESULTS.successful
    if record_steps:
        ends = sol.ys[1]
        sizes = ends - jnp.concatenate([jnp.reshape(t0, (1,)), ends[:-1]])
        counted = jnp.isfinite(sizes)
        if skip_slivers:
            # The jump restarts at nextafter(t), so the clipped step's remainder is a sliver.
            counted = counted & ~(sizes <= 16.0 * jnp.finfo(sizes.dtype).eps * jnp.abs(ends))
        min_step = jnp.min(jnp.where(counted, sizes, jnp.inf))
        t_end = jnp.max(jnp.where(jnp.isfinite(ends), ends, t0))
    else:
        min_step = jnp.full((), jnp.nan)
        t_end = jnp.where(success, t1, jnp.nan)
    span = (t1 if mean_over_t1 else t_end) - t0
    return SolveStatistics(
        num_steps=sol.stats["num_steps"],
        num_accepted=num_accepted,
        num_rejected=sol.stats["num_rejected_steps"],
        min_step=min_step,
        mean_step=span / jnp.maximum(num_accepted, 1),
        t_end=t_end,
        success=success,
        result=jnp.asarray(sol.result._value, jnp.int32),
    )


def failure_message(code) -> str:
    """diffrax's explanation of a solve's result code (`SolveStatistics.result`), the text
    its `throw=True` would raise with; "success" for 0."""
    messages = diffrax.RESULTS._index_to_message
    code = int(code)
    if 0 <= code < len(messages):
        return messages[code] or "success"
    return f"unknown diffrax result code {code}"


@contextlib.contextmanager
def no_host_callbacks():
    """Trace diffrax solves without equinox's host callbacks: `error_if` checks give NaNs.

    diffrax checks its inputs with `eqx.error_if` (e.g. "saveat.ts must be increasing"),
    which under a trace is a host callback: JAX never writes a program holding one to the
    persistent compilation cache. Inside this context, equinox's default error mode is
    "nan" (the checked value becomes NaN when a check fails, and nothing calls the host);
    callers check the inputs on the host beforehand and the result flags afterwards. A mode
    the user set through `EQX_ON_ERROR` other than "raise" (a debugging breakpoint) is
    kept. Use it around solves with `throw=False`, the same for every trace of a solve
    (JAX reuses a traced solve for the same static arguments).
    """
    import equinox._errors as errors  # the mode `error_if` reads when it is traced

    previous = getattr(errors, "EQX_ON_ERROR", None)
    if previous != "raise":
        yield
        return
    errors.EQX_ON_ERROR = "nan"
    try:
        yield
    finally:
        errors.EQX_ON_ERROR = previous
