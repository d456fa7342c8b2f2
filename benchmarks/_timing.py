"""Timing shared by the benchmarks: calls timed in interleaved rounds, the best of each."""

import time
from collections.abc import Callable, Sequence

import jax


def interleaved_best(
    calls: Sequence[Callable[[], object]], repeats: int, *, warmup: bool = False
) -> list[float]:
    """Best wall time [s] of each zero-argument call over `repeats` interleaved rounds.

    Each round calls every one once (waiting for its result with `block_until_ready`), so a
    drift of the machine's speed, up to ~1.5x within an hour on the 2-core box, hits them
    all alike instead of biasing their ratios. With `warmup`, each is called once untimed
    first (its first call may still allocate or load).

    Args:
        calls: the calls to time. repeats: rounds (>= 1). warmup: one untimed call each.

    Returns:
        One best time [s] per call, in the order given.
    """
    if warmup:
        for call in calls:
            jax.block_until_ready(call())
    best = [float("inf")] * len(calls)
    for _ in range(repeats):
        for i, call in enumerate(calls):
            start = time.perf_counter()
            jax.block_until_ready(call())
            best[i] = min(best[i], time.perf_counter() - start)
    return best
