"""The fixed-interval (Rauch-Tung-Striebel) smoother of the continuous-discrete EKF.

For a record analysed afterwards the best estimate at a sample uses the whole record. The
extended RTS smoother runs the filter forward (`ekf.run_steps`) and then, backward from the
last sample, combines each filtered posterior (x_k, P_k) with the smoothed moments of the
next sample:

    G_k = P_k Phi_k^T P_{k+1|k}^-1,
    x^s_k = x_k + G_k (x^s_{k+1} - x_{k+1|k}),
    P^s_k = P_k + G_k (P^s_{k+1} - P_{k+1|k}) G_k^T,

(x_{k+1|k}, P_{k+1|k}) the filter's prediction from sample k to k+1 and Phi_k its transition
matrix. The forward pass stores them as it predicts (`ekf.predict_with_transition` in the
filter's own step): the filter's own discretisation (RK4 mean; Phi the product of the
substeps' I + A h + (A h)^2/2; Qd with the held measured input's B Sigma_u B^T dt^2), the
very numbers the filter used, so on a linear model this is the exact RTS smoother of the
discrete system the filter runs, and the backward pass evaluates no dynamics (only the
gain, the bounds and the outputs). What the filter does at a sample (a missing measurement,
the split start, iterations, the bounds' truncation) is in its posterior, so the backward
pass needs nothing of it; non-uniform times enter through each interval's dt.

State bounds (`FilterOptions(constrain=True)`): each smoothed (x^s_k, P^s_k) is PDF-truncated
to the model's bounds (`filters.constraints.truncate`) before the next backward step uses
it, the same information the filter applies after its updates; the smoothed mean then lies
inside the bounds and its variance is not larger than the untruncated one. (A Gaussian
truncated twice shrinks twice, but the double count is not what limits the smoothed std's
honesty: on the thesis manoeuvre the default nd's smoothed coverage is the same to 0.2%
with the backward truncation left out; see docs/model.md, "Smoothing".)

Outputs and their std are `_innovation.output_moments` of the smoothed moments, exactly as
the filter reports its own. The innovation, S, log-likelihood and NIS of a smoothed result
are the filter's (they describe the forward pass's predictions of z).

Divergence: a run that diverged at sample d is smoothed over samples 0 .. d-1 (the fixed
interval ends there); from d on the smoothed values are the filter's held ones and the
result says it diverged. The gain is solved in correlation form, with a tiny pivot where
the predicted covariance is singular to rounding (`_gain`); a backward step whose gain is
still not finite leaves that sample at its filtered moments and marks the result diverged
there.

Memory: `smooth(..., chunk_size=L)` runs the forward pass in chunks of L samples keeping
only the filter state at each chunk's start (the checkpoints), then walks the chunks
backward, re-running each chunk's forward pass from its checkpoint to get its filtered
and predicted moments and smoothing it; only 3 L full (n, n) matrices (P, P_{k|k-1}, Phi)
exist at a time. The backward pass over moments already at hand is `smooth_moments`: long
logs (`workflows.logs`) run the filter once, write each sample's `FilterMoments` to a
temporary file and smooth them chunk by chunk from a host loop (`workflows._log_smoothing`).
Everything is `jit`, `vmap` and `grad` friendly.

Cost: the one-pass form is the filter (which also stores P, the prediction and Phi) plus a
backward pass without dynamics (its gain, its bounds and its outputs, in one scan step that
reads each stored matrix once): on the 3 s thesis manoeuvre, 16 records vmapped on a CPU,
about 1.4-1.5 filters for the default nd and 2.0-2.1 for the 17-state ls, whose backward
step (two 17 x 17 products and the 17-pivot elimination) is dearer than its filter step
relative to the nd's. The checkpointed form runs the filter twice (a bounded memory cannot
hold what the backward pass needs of the first pass), so it costs about 1.9-2.8 filters; the
log path, about 1.5 (the filter's pass and writing the moments, then the backward pass);
`benchmarks/bench_smoother.py` measures them.
"""

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._linalg import symmetrize
from .._types import Array, ArrayLike, Bool, Float, Int
from ._innovation import output_moments
from .constraints import truncate
from .ekf import (
    AbstractDesignModel,
    FilterOptions,
    FilterResult,
    FilterState,
    _check_run_inputs,
    _run_steps,
    init_state,
    model_bounds,
    run_steps,
)


class SmootherCarry(NamedTuple):
    """What the backward pass carries from a sample to the one before it.

    Attributes:
        x: (n,) smoothed mean of the later sample. P: (n, n) its smoothed covariance.
        x_pred, P_pred: (n,), (n, n) the filter's prediction of that sample from the one
            before. Phi: (n, n) the transition matrix of that prediction.
        ok: () whether it is a real, smoothed sample (False after the end of the record,
            on padding and from a divergence on): the sample before is then left filtered.
        fail_index: () the first sample whose backward step failed, or `never`.
    """

    x: Float[Array, " n"]
    P: Float[Array, "n n"]
    x_pred: Float[Array, " n"]
    P_pred: Float[Array, "n n"]
    Phi: Float[Array, "n n"]
    ok: Bool[Array, ""]
    fail_index: Int[Array, ""]


def end_carry(n: int, *, never: int) -> SmootherCarry:
    """The carry after the last sample of a record: nothing later to smooth with.

    Args:
        n: number of states. never: the `fail_index` of a backward pass that does not fail
            (e.g. the number of samples T).
    """
    zeros, eye = jnp.zeros(n), jnp.eye(n)
    return SmootherCarry(zeros, eye, zeros, eye, eye, jnp.array(False),
                         jnp.array(never, jnp.int32))  # fmt: skip


class SmootherResult(eqx.Module):
    """The smoothed and the filtered estimates of one record.

    Attributes:
        smoothed: a `FilterResult` with the smoothed x, P_diag, P (full only with
            `FilterOptions(full_covariance=True)`), outputs and outputs_std; its innovation
            terms are the filter's; `diverged` / `diverged_index` also flag a failed
            backward step.
        filtered: the filter's own `FilterResult` (P full only with `full_covariance`).
    """

    smoothed: FilterResult
    filtered: FilterResult


# The pivot that replaces a non-positive one in the predicted correlation's factor.
_JITTER = 1e-9


def _solve_spd(C, M):
    """C^-1 M for a symmetric positive semi-definite C: Gauss-Jordan elimination, no pivoting.

    For a positive definite C the pivots are those of its Cholesky factorisation (squared),
    so no pivoting is needed; column j is one vector step on the shrinking augmented matrix,
    so the program has O(n) operations instead of a factor's and two triangular solves'
    scalar ones: what keeps the backward pass of the 17-state LS filter cheap. A pivot
    <= 0 (a direction without process noise whose variance the filter squeezed to
    rounding) becomes `_JITTER` there only: a slightly shorter gain along that direction.
    The rejected pivot never divides, so gradients stay finite.
    """
    n = C.shape[0]
    A = jnp.concatenate([C, M], axis=1)
    for j in range(n):
        # A holds the columns j.. of C and M, eliminated in the columns before j.
        column = A[:, 0]
        pivot = jnp.where(column[j] > 0, column[j], _JITTER)
        row = A[j, 1:] / pivot
        A = (A[:, 1:] - jnp.outer(column, row)).at[j].set(row)
    return A


def _gain(P, P_pred, Phi):
    """The smoother gain G = P Phi^T P_pred^-1 = (P_pred^-1 Phi P)^T (P, P_pred symmetric).

    Solved in correlation form, P_pred = D C D with D = sqrt(diag P_pred): the ND filter's
    variances span twenty orders of magnitude (a P0 of 1e6 beside a bound-squeezed lambda),
    which C does not (`_solve_spd`).
    """
    d = jnp.sqrt(jnp.maximum(jnp.diagonal(P_pred), jnp.finfo(P_pred.dtype).tiny))
    C = P_pred / (d[:, None] * d[None, :])
    return (_solve_spd(C, (Phi @ P) / d[:, None]) / d[:, None]).T


class FilterMoments(NamedTuple):
    """What the backward pass reads of the forward pass over a segment, per sample.

    Attributes:
        x: (T, n) filtered means. P: (T, n, n) filtered covariances.
        x_pred, P_pred: (T, n), (T, n, n) the filter's prediction of each sample from the
            one before. Phi: (T, n, n) the transition matrix of that prediction.
    """

    x: Float[Array, "T n"]
    P: Float[Array, "T n n"]
    x_pred: Float[Array, "T n"]
    P_pred: Float[Array, "T n n"]
    Phi: Float[Array, "T n n"]


def _backward(model, options, bounds, carry, us, moments, ok, index, *, outputs_in_scan):
    """The RTS backward pass over one segment of filtered moments, from its end.

    The carry brings each sample the prediction of the sample after it (so the stored
    arrays are read once, in place). `outputs_in_scan`: evaluate the outputs in the scan
    step (best for a batch of records, `vmap`); else once after it, batched over time (best
    for one long record: one evaluation of the output Jacobian for the whole segment
    instead of T small ones), which needs the T smoothed covariances.
    """

    def body(carry, inp):
        u, x, P, x_pred_k, P_pred_k, Phi_k, ok_k, k = inp
        # Nothing later to smooth with: the prediction over dt = 0 (x, P, I), so that the
        # discarded branch stays finite (a NaN there would poison the gradient of `where`).
        x_pred = jnp.where(carry.ok, carry.x_pred, x)
        P_pred = jnp.where(carry.ok, carry.P_pred, P)
        Phi = jnp.where(carry.ok, carry.Phi, jnp.eye(x.shape[0], dtype=x.dtype))
        G = _gain(P, P_pred, Phi)
        finite = jnp.all(jnp.isfinite(G))
        G = jnp.where(finite, G, 0.0)
        x_s = x + G @ (carry.x - x_pred)
        P_s = symmetrize(P + G @ (carry.P - P_pred) @ G.T)
        if bounds is not None:
            x_s, P_s = truncate(x_s, P_s, *bounds)
        use = carry.ok & ok_k
        failed = use & ~finite
        use = use & finite
        x_s = jnp.where(use, x_s, x)
        P_s = jnp.where(use, P_s, P)
        fail = jnp.where(failed, jnp.minimum(carry.fail_index, k), carry.fail_index)
        new = SmootherCarry(x_s, P_s, x_pred_k, P_pred_k, Phi_k, ok_k, fail)
        if not outputs_in_scan:
            return new, (x_s, P_s)
        y, y_std = output_moments(model, x_s, P_s, u)
        emitted = (x_s, jnp.diagonal(P_s), P_s if options.full_covariance else None, y, y_std)
        return new, emitted

    body = jax.checkpoint(body) if options.checkpoint else body
    sequence = (us, *moments, ok, index)
    carry, emitted = jax.lax.scan(body, carry, sequence, reverse=True)
    if outputs_in_scan:
        return carry, emitted
    x_s, P_s = emitted

    def outputs(x, P, u):
        return jax.vmap(lambda x, P, u: output_moments(model, x, P, u))(x, P, u)

    y, y_std = (jax.checkpoint(outputs) if options.checkpoint else outputs)(x_s, P_s, us)
    P_diag = jnp.diagonal(P_s, axis1=1, axis2=2)
    return carry, (x_s, P_diag, P_s if options.full_covariance else None, y, y_std)


def smooth_moments(
    model: AbstractDesignModel,
    moments: FilterMoments,
    us: Float[ArrayLike, "T p"],
    *,
    carry: SmootherCarry | None = None,
    options: FilterOptions | None = None,
    valid: Bool[ArrayLike, " T"] | None = None,
    offset: Int[ArrayLike, ""] = 0,
    diverged_index: Int[ArrayLike, ""],
    outputs_in_scan: bool = True,
) -> tuple[SmootherCarry, tuple]:
    """The backward pass over one segment whose forward pass is already run; no checks.

    Args:
        model, options: as `ekf.run_steps`. moments: the segment's `FilterMoments` (of a
            forward pass with the same model and options). us: (T, p) its inputs.
        carry, valid, offset: as `smooth_steps`. diverged_index: the whole run's
            `diverged_index`; samples from it on are not smoothed.
        outputs_in_scan: where the outputs are evaluated (`_backward`; the same numbers
            to rounding).

    Returns:
        (the carry for the segment before, (x (T, n), P_diag (T, n), P (T, n, n) or None
        unless `options.full_covariance`, outputs (T, k), outputs_std (T, k)) smoothed).
    """
    options = FilterOptions() if options is None else options
    bounds = model_bounds(model, options)
    us = jnp.asarray(us, float)
    T, n = moments.x.shape
    index = jnp.asarray(offset, jnp.int32) + jnp.arange(T, dtype=jnp.int32)
    ok = index < jnp.asarray(diverged_index)
    if valid is not None:
        ok = ok & jnp.asarray(valid, bool)
    if carry is None:
        carry = end_carry(n, never=T)
    return _backward(model, options, bounds, carry, us, moments, ok, index,
                     outputs_in_scan=outputs_in_scan)  # fmt: skip


def smooth_steps(
    model: AbstractDesignModel,
    state: FilterState,
    ts: Float[ArrayLike, " T"],
    us: Float[ArrayLike, "T p"],
    zs: Float[ArrayLike, "T m"],
    *,
    carry: SmootherCarry | None = None,
    options: FilterOptions | None = None,
    valid: Bool[ArrayLike, " T"] | None = None,
    offset: Int[ArrayLike, ""] = 0,
    diverged_index: Int[ArrayLike, ""] | None = None,
) -> tuple[SmootherCarry, FilterResult, FilterResult]:
    """Filter one segment of a record from its checkpoint, then smooth it backward; no checks.

    Args:
        model, options: as `ekf.run_steps`. state: the filter state before ts[0] (the
            segment's checkpoint). ts, us, zs, valid: the segment's samples (as
            `ekf.run_steps`; invalid samples are padding and are not smoothed).
        carry: the smoothed moments of the sample after the segment (the carry returned by
            the next segment's call); None: the segment ends the record.
        offset: index of ts[0] in the whole record. diverged_index: the whole run's
            `diverged_index` (from its forward pass); samples from it on are not smoothed.
            None: this segment's own (the segment is the whole record).

    Returns:
        (the carry for the segment before, the smoothed and the filtered `FilterResult` of
        the segment; the filtered one has P full only with `options.full_covariance`).
    """
    options = FilterOptions() if options is None else options
    ts = jnp.asarray(ts, float)
    us = jnp.asarray(us, float)
    full = dataclasses.replace(options, full_covariance=True)
    final, filtered, prediction = _run_steps(model, state, ts, us, zs, full, valid, transition=True)
    d = final.diverged_index if diverged_index is None else jnp.asarray(diverged_index)
    moments = FilterMoments(filtered.x, filtered.P, *prediction)
    carry, (x, P_diag, P, y, y_std) = smooth_moments(
        model, moments, us, carry=carry, options=options, valid=valid, offset=offset,
        diverged_index=d,
    )  # fmt: skip
    fail = carry.fail_index < jnp.asarray(offset, jnp.int32) + ts.shape[0]  # failed here
    smoothed = dataclasses.replace(
        filtered, x=x, P_diag=P_diag, P=P, outputs=y, outputs_std=y_std,
        diverged=filtered.diverged | fail,
        diverged_index=jnp.minimum(filtered.diverged_index, carry.fail_index),
    )  # fmt: skip
    if not options.full_covariance:
        filtered = dataclasses.replace(filtered, P=None)
    return carry, smoothed, filtered


def smooth(
    model: AbstractDesignModel,
    x0: Float[ArrayLike, " n"],
    P0: Float[ArrayLike, "n n"],
    ts: Float[ArrayLike, " T"],
    us: Float[ArrayLike, "T p"],
    zs: Float[ArrayLike, "T m"],
    *,
    options: FilterOptions | None = None,
    chunk_size: int | None = None,
) -> SmootherResult:
    """Run the continuous-discrete EKF over a record and smooth it (extended RTS).

    The arguments are those of `ekf.run_filter` (the same checks, the same filter); see the
    module docstring for what the smoother does with missing data, bounds and divergence.
    Batch with `jax.vmap`; differentiate with `jax.grad`.

    Args:
        model: the design model.
        x0: (n,) prior mean at ts[0]. P0: (n, n) prior covariance, positive definite.
        ts: (T,) strictly increasing sample times [s] (need not be uniform).
        us: (T, p) inputs at the sample times. zs: (T, m) measurements (NaN = missing).
        options: the filter's settings (default `FilterOptions()`); `full_covariance` also
            returns the smoothed and filtered P at every sample (T, n, n).
        chunk_size: None: one forward and one backward pass (3 T (n, n) matrices in memory).
            L: the checkpointed form, about 3 L (n, n) matrices in memory at a time for one
            more forward pass (the record is cut into C = ceil(T / L) chunks of
            ceil(T / C) <= L samples, the last one padded).

    Returns:
        A `SmootherResult` (smoothed, filtered).

    Example:
        >>> import equinox as eqx
        >>> import jax
        >>> import vke_jax as vk
        >>> traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
        ...                    rate=100.0, duration=0.5)
        >>> z = vk.sample_sensors(traj, key=jax.random.key(0))
        >>> model = vk.LinearStochasticModel()
        >>> us, zs = model.signals(traj.inputs[:, 0], traj.inputs[:, 1], z)
        >>> x0, P0 = vk.ls_initial_state(0.1)
        >>> out = eqx.filter_jit(smooth)(model, x0, P0, traj.ts, us, zs)  # one program
        >>> out.smoothed.x.shape, bool(out.smoothed.diverged)
        ((51, 17), False)
    """
    options = FilterOptions() if options is None else options
    _check_run_inputs(model, x0, P0, ts, us, zs)
    model_bounds(model, options)
    if chunk_size is not None and not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"chunk_size must be None or an int >= 1, got {chunk_size!r}.")
    T = np.shape(ts)[0]
    ts = jnp.asarray(ts, float)
    us = jnp.asarray(us, float)
    zs = jnp.asarray(zs, float)
    state = init_state(x0, P0, ts[0], us[0], never=T)
    if chunk_size is None or chunk_size >= T:
        _, smoothed, filtered = smooth_steps(model, state, ts, us, zs, options=options)
        return SmootherResult(smoothed, filtered)
    return _smooth_chunked(model, state, ts, us, zs, options, chunk_size)


def _smooth_chunked(model, state, ts, us, zs, options, chunk_size):
    T = ts.shape[0]
    C = -(-T // chunk_size)
    # C equal chunks of at most chunk_size samples: fewer than C padding samples (not up
    # to chunk_size - 1, each costing a filter and a smoother step).
    L = -(-T // C)
    pad = C * L - T

    def padded(a, fill):
        tail = jnp.broadcast_to(fill, (pad, *a.shape[1:])).astype(a.dtype)
        return jnp.concatenate([a, tail]).reshape(C, L, *a.shape[1:])

    # Padding: the last time (dt = 0) and input, no measurement; marked invalid.
    chunks = (padded(ts, ts[-1]), padded(us, us[-1]), padded(zs, jnp.nan),
              padded(jnp.ones(T, bool), False))  # fmt: skip
    no_outputs = dataclasses.replace(options, full_covariance=False)

    def forward(state, chunk):
        t, u, z, ok = chunk
        new, _ = run_steps(model, state, t, u, z, options=no_outputs, valid=ok)
        return new, state

    final, checkpoints = jax.lax.scan(forward, state, chunks)

    def backward(carry, inp):
        start, chunk, c = inp
        t, u, z, ok = chunk
        carry, smoothed, filtered = smooth_steps(
            model, start, t, u, z, carry=carry, options=options, valid=ok, offset=c * L,
            diverged_index=final.diverged_index,
        )  # fmt: skip
        return carry, (smoothed, filtered)

    carry = end_carry(state.x.shape[0], never=T)
    index = jnp.arange(C, dtype=jnp.int32)
    carry, (smoothed, filtered) = jax.lax.scan(
        backward, carry, (checkpoints, chunks, index), reverse=True
    )

    def joined(result: FilterResult, failed) -> FilterResult:
        per_sample = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)
                      if f.name not in ("diverged", "diverged_index")}  # fmt: skip
        per_sample = {k: None if v is None else v.reshape(C * L, *v.shape[2:])[:T]
                      for k, v in per_sample.items()}  # fmt: skip
        index = jnp.minimum(final.diverged_index, failed)
        return FilterResult(**per_sample, diverged=final.diverged | (failed < T),
                            diverged_index=index)  # fmt: skip

    return SmootherResult(joined(smoothed, carry.fail_index), joined(filtered, T))


__all__ = [
    "FilterMoments",
    "SmootherCarry",
    "SmootherResult",
    "end_carry",
    "smooth",
    "smooth_moments",
    "smooth_steps",
]
