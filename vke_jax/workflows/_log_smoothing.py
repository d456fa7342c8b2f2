"""The RTS smoother over a long log in chunks (`vke estimate --smooth`), for `workflows.logs`.

Two host loops over chunks of `length` samples (the last one padded with invalid samples,
so every chunk runs the same two compiled programs): the forward pass keeps only the filter
state at the start of each chunk (the checkpoints); the backward pass walks the chunks from
the last, re-runs each chunk's filter from its checkpoint and smooths it
(`filters.smoother.smooth_steps`), carrying the smoothed moments of the chunk's first
sample to the chunk before. Memory: the checkpoints, one chunk's covariances, and the
(T, k) estimate tables, never T covariances.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..filters.ekf import init_state, run_steps
from ..filters.smoother import end_carry, smooth_steps


@eqx.filter_jit
def _forward(est, state, ts, us, zs, valid):
    return run_steps(est.model, state, ts, us, zs, options=est.options, valid=valid)[0]


@eqx.filter_jit
def _backward(est, state, carry, ts, us, zs, valid, offset, diverged_index):
    carry, smoothed, filtered = smooth_steps(
        est.model, state, ts, us, zs, carry=carry, options=est.options, valid=valid,
        offset=offset, diverged_index=diverged_index,
    )  # fmt: skip
    # Only the reported columns leave the program.
    sm = est.as_run(smoothed)
    return carry, (sm.estimate, sm.std, sm.lam, sm.lam_std)


def smooth_log(est, x0, P0, ts, us, zs, *, length: int, never: int, checkpoints=None):
    """Smoothed (and filtered) estimate columns of a whole log, chunk by chunk.

    Args:
        est: a `FilterEstimator`. x0, P0: the prior. ts (T,), us (T, p), zs (T, m): the
            log's times, inputs and measurements (NumPy, validated). length: rows per
            chunk. never: the `diverged_index` of a run that does not diverge.
        checkpoints: the filter states before each chunk of `length` rows from a forward
            pass already run (`init_state(x0, P0, ts[0], us[0], never=never)` first) and
            the state after the last; None, or too few: run the forward pass here.

    Returns:
        (smoothed, diverged_index): smoothed is (estimate (T, 7), std (T, 7), lam (T,),
        lam_std (T,)) as NumPy arrays; diverged_index the first diverged sample, or `never`
        (from it on the values are the filter's held ones).
    """
    T = len(ts)
    starts = list(range(0, T, length))

    def chunk(i):
        n = min(length, T - i)
        pad = length - n

        def padded(a, fill):
            a = a[i : i + n]
            return np.concatenate([a, np.broadcast_to(fill, (pad, *a.shape[1:]))]) if pad else a

        valid = np.arange(length) < n
        return (padded(ts, ts[i + n - 1]), padded(us, us[i + n - 1]), padded(zs, np.nan),
                valid, n)  # fmt: skip

    if checkpoints is None or len(checkpoints) != len(starts) + 1:
        state = init_state(x0, P0, ts[0], us[0], never=never)
        checkpoints = []
        for i in starts:
            t, u, z, valid, _ = chunk(i)
            checkpoints.append(state)
            state = _forward(est, state, t, u, z, valid)
        checkpoints.append(state)
    diverged_index = checkpoints[-1].diverged_index
    checkpoints = checkpoints[:-1]
    carry = end_carry(len(x0), never=never)
    parts = []
    for i, start in reversed(list(zip(starts, checkpoints, strict=True))):
        t, u, z, valid, n = chunk(i)
        carry, sm = _backward(est, start, carry, t, u, z, valid, jnp.asarray(i, jnp.int32),
                              diverged_index)  # fmt: skip
        parts.append([np.asarray(a)[:n] for a in sm])
    smoothed = tuple(np.concatenate(column) for column in zip(*reversed(parts), strict=True))
    return smoothed, int(diverged_index)
