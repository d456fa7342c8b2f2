"""Multi-rate alignment: signals on their own time bases put on one uniform time grid.

The grid runs at `rate` [Hz] (default: the fastest signal's, 1 / its median sample
interval) from the latest first sample of the inputs to the earliest last sample of the
inputs: an input is never invented outside the times it was measured.

- A **measurement** (yaw rate, accelerations, wheel speeds where the estimator measures
  them, as the LS filter does) appears only at its own samples: each sample goes to the
  nearest grid time (at most half a grid step away; exactly on it when the file's time
  bases share the grid's origin and the rates divide `rate`), every other grid row is NaN,
  which the filter treats as "no measurement" exactly. When several samples fall on one
  grid time the nearest is kept and the others are counted in `Aligned.dropped`.
- An **input** (the estimator's `input_names`: steering, brake torque, the wheel speeds of
  a filter that takes them as inputs) is needed at every grid time and is **linearly
  interpolated** between its samples. Steering and wheel speeds are smooth at the rates
  loggers record them, so interpolation is second-order accurate, where a zero-order hold
  would delay the input by half a sample interval on average (a delayed steering angle
  biases the yaw response). NaN input samples are skipped.

A gap (a sample interval longer than `gap_factor` times the signal's median interval) is
reported in `Aligned.gaps`: over it a measurement is missing and an input is a straight line.
"""

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from .readers import median_rate

GAP_FACTOR = 5.0


class Gap(NamedTuple):
    """A stretch with no samples of a signal: from `start` to `end` [s]."""

    signal: str
    start: float
    end: float


class Aligned(NamedTuple):
    """Signals on one grid.

    Attributes:
        columns: {"t": (T,) grid times [s], signal: (T,) values (NaN: no measurement)}.
        rate: the grid rate [Hz].
        gaps: the gaps found (`Gap`), by signal then time.
        dropped: {measurement: samples that shared a grid time with a nearer one}.
    """

    columns: dict[str, np.ndarray]
    rate: float
    gaps: tuple[Gap, ...]
    dropped: dict[str, int]


def check_time_base(t: np.ndarray, source: str) -> None:
    """Sample times finite and strictly increasing.

    Raises:
        ValueError: naming `source` and the first sample where time stops or goes backwards.
    """
    t = np.asarray(t, float)
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise ValueError(f"{source}: sample {bad[0]} has no finite time.")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = int(back[0]) + 1
        verb = "goes backwards" if t[i] < t[i - 1] else "repeats"
        raise ValueError(
            f"{source}: the time base {verb} at sample {i} (t = {t[i]!r} s after "
            f"{t[i - 1]!r} s); sample times must be strictly increasing."
        )


def align(
    signals: Mapping[str, tuple[np.ndarray, np.ndarray]],
    inputs: Sequence[str],
    *,
    rate: float | None = None,
    gap_factor: float = GAP_FACTOR,
    sources: Mapping[str, str] | None = None,
) -> Aligned:
    """Put signals with their own time bases on one grid (see the module docstring).

    Args:
        signals: {signal: (t (n,) [s], values (n,))}, each on its own time base.
        inputs: which of them are inputs (interpolated); the others are measurements.
        rate: grid rate [Hz]; default the fastest signal's.
        gap_factor: a sample interval over this many median intervals is a gap.
        sources: {signal: how messages name it}; default "signal 'NAME'".

    Returns:
        An `Aligned` (columns with "t" first, rate, gaps, dropped).

    Raises:
        ValueError: a time base that is not strictly increasing, an input with fewer than
            two samples, inputs that do not overlap in time, or a bad `rate`.

    Example:
        >>> t1, t2 = np.arange(5) * 0.1, np.arange(9) * 0.05
        >>> a = align({"delta": (t1, t1), "r": (t2, t2)}, ["delta"])
        >>> a.rate, a.columns["t"].shape
        (20.0, (9,))
        >>> bool(np.allclose(a.columns["delta"], a.columns["t"]))
        True
    """
    sources = dict(sources or {})
    name = lambda s: sources.get(s, f"signal {s!r}")  # noqa: E731
    for s, (t, v) in signals.items():
        if np.shape(t) != np.shape(v) or np.ndim(t) != 1:
            raise ValueError(f"{name(s)}: times {np.shape(t)} and values {np.shape(v)} differ.")
        check_time_base(t, name(s))
    missing = [s for s in inputs if s not in signals]
    if missing:
        raise ValueError(f"inputs {missing} are not among the signals {list(signals)}.")
    for s in inputs:
        if np.isfinite(signals[s][1]).sum() < 2:
            raise ValueError(f"{name(s)}: an input needs at least two present samples.")
    if rate is None:
        rates = [median_rate(t) for t, _ in signals.values()]
        rate = max(r for r in rates if np.isfinite(r))
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive number of Hz, got {rate!r}.")
    t0 = max(float(signals[s][0][np.isfinite(signals[s][1])][0]) for s in inputs)
    t1 = min(float(signals[s][0][np.isfinite(signals[s][1])][-1]) for s in inputs)
    if t1 <= t0:
        spans = {s: (float(signals[s][0][0]), float(signals[s][0][-1])) for s in inputs}
        raise ValueError(f"the inputs do not overlap in time: {spans} [s].")
    n = int(np.floor((t1 - t0) * rate + 1e-9)) + 1
    grid = t0 + np.arange(n) / rate
    columns = {"t": grid}
    dropped = {}
    gaps = []
    for s, (t, v) in signals.items():
        t, v = np.asarray(t, float), np.asarray(v, float)
        if t.size >= 2:
            dt = np.diff(t)
            for i in np.flatnonzero(dt > gap_factor * np.median(dt)):
                gaps.append(Gap(s, float(t[i]), float(t[i + 1])))
        if s in inputs:
            ok = np.isfinite(v)
            columns[s] = np.interp(grid, t[ok], v[ok])
            continue
        k = np.rint((t - t0) * rate).astype(np.int64)
        inside = (k >= 0) & (k < n)
        k, tv, vv = k[inside], t[inside], v[inside]
        order = np.argsort(np.abs(tv - grid[k]), kind="stable")
        _, first = np.unique(k[order], return_index=True)
        keep = order[first]
        col = np.full(n, np.nan)
        col[k[keep]] = vv[keep]
        columns[s] = col
        dropped[s] = int(k.size - keep.size)
    return Aligned(columns, float(rate), tuple(gaps), dropped)


__all__ = ["GAP_FACTOR", "Aligned", "Gap", "align", "check_time_base"]
