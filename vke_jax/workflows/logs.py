"""Estimation on recorded logs: validate a sensor log, run an estimator, write estimates.

A log is a table with a header (CSV file, mapping of arrays, or pandas DataFrame; read by
`vke_jax.io.logs`), SI units, columns in any order (extra columns ignored): ``t`` [s], the
sample times, strictly increasing (need not be uniform), and the estimator's
`signal_names` (`required_columns`). For the package's estimators these are

- ``delta`` [rad] steer angle (an input);
- ``omega_f``, ``omega_r`` [rad/s] wheel speeds (inputs of the ND filter and of the
  kinematic estimator, measurements of the LS filter);
- ``r`` [rad/s] yaw rate, ``ax``, ``ay`` [m/s^2] accelerations (measurements);
- ``Tb`` [N m] brake torque, only for the LS filter (an input).

An empty cell (or NaN) in a measurement column is a missing measurement: the filter skips it.
Blank lines (every cell empty) are skipped.
An input (the estimator's `input_names`) cannot be missing: an empty input cell holds the
last present value of that input (zero-order hold, as the filter holds inputs between
samples); an input missing in the first row is an error.

A log has no true initial state. The filters start from the data (the estimator's
`log_prior`): vx0 = Rw (omega_f + omega_r)/2 and r0 = r of the first row, vy0 = 0,
lambda0 = 1, with the prior variances `LOG_PRIOR_VAR` (vx, vy: 1 m^2/s^2, r: 0.01 rad^2/s^2,
lambda: 1; the ND suspension states: the estimator's `suspension_P0` (1e-3 for "nd", a car
driving normally), else 1, the rates' physical range; the LS wheel speeds:
1 rad^2/s^2, the LS force chains: the thesis' 1e6). Every one of these is a keyword of
`estimate`.

Long logs are processed in chunks of `chunk_size` rows: a filter estimator carries its
`FilterState` (x, P, time, held input, sample index, divergence) from one chunk to the next
(`vke_jax.filters.ekf.run_steps`), so the result equals the unchunked run, the split start
spanning chunks included. The filter itself runs every chunk in pieces of `PIECE` samples,
the last one padded with samples marked invalid (they leave the state as it is): one
compiled program per filter configuration, whatever the log's length and the chunk size
(a second log reuses it, from the persistent compilation cache in a new process). An
estimator without a design model (the kinematic) is memoryless and runs block by block.
`estimate_csv` streams a CSV file: it validates the whole file first (so a bad file fails
before any work), then reads, filters and writes one chunk at a time (a log of up to
`HOLD_ROWS` rows is kept from the check instead of being read twice).

`smooth=True` (`vke estimate --smooth`) writes the fixed-interval (RTS) smoother's estimates
in the same columns instead (`filters.smoother`, `_log_smoothing`). The filter's pass also
writes each row's filtered and predicted moments to a temporary file, removed afterwards:
2.6 kB a row for nd, 5 kB for ls, beside the output for `estimate_csv` and in `TMPDIR` for
`estimate`. The backward pass reads them back and smooths one chunk at a time, so memory
holds a few chunks' covariances and the (T, columns) tables, and the filter runs once. With
`keep_filtered=True` the filter's values follow as `<name>_filt` columns.

If the filter diverges, the estimates from the first diverged row on are NaN and
`LogEstimate.diverged_row` / `LogRun.diverged_row` say where, `diverged_time` when and
`diverged_reason` which health check failed (`evaluation.diagnostics.divergence_reason`).

Every run is also judged for model fit (`evaluation.diagnostics.FitMonitor`): the last
column, ``fit_ok``, is 1 where the filter's innovations stay within their windowed
chi-square bound and 0 where they do not (and on diverged rows, and on every row when the
data checks of the whole log, run before the filter, name a likely cause: accelerations in
g, wheel speeds in m/s, a negated brake torque, zero wheel speeds while moving, squeezed
times; empty for an estimator without innovations), and `LogEstimate.fit` / `LogRun.fit`
is the `FitReport` whose `message` names the worst signals, the time span and likely causes
(units, signs).
"""

import contextlib
import dataclasses
import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import check_covariance, check_increasing
from .._constants import ESTIMATE_NAMES
from ..estimators import AbstractEstimator, FilterEstimator, estimator_names, get_estimator
from ..estimators.smoothed import SmoothedEstimator
from ..evaluation.diagnostics import FitMonitor, FitReport, default_fit_margin, divergence_reason
from ..exported_programs import persistent_program
from ..filters.ekf import FilterOptions, _run_steps, init_state, model_bounds, run_steps
from ..filters.smoother import FilterMoments
from ..io.files import atomic_open
from ..io.logs import as_columns, csv_blocks
from ..io.tables import format_cell, write_rows
from ..vehicle.params import VehicleParams
from ._log_smoothing import MomentStore, pack_moments, smooth_log

MIN_ROWS = 10
DEFAULT_CHUNK = 20_000
# The filter runs a log in pieces of this many samples, the last one padded: one compiled
# program per filter configuration for every log and chunk size (short logs cost at most
# PIECE padded steps, long ones lose at most PIECE - 1 steps to padding).
PIECE = 2048
# `estimate_csv` keeps a log's validated columns from the check pass up to this many rows
# (8 columns: 32 MiB) instead of reading the file a second time.
HOLD_ROWS = 500_000
# Unit checks: beyond these a log is almost surely in other units.
MAX_DELTA = 1.0  # rad (57 deg at the road wheel)
MAX_WHEEL_SPEED = 150.0  # m/s of wheel surface speed (540 km/h): more looks like rpm
MAX_YAW_RATE = 5.0  # rad/s: more looks like deg/s
# The `diverged_index` of a filter state that has not diverged (any row index is below it).
_NEVER = np.iinfo(np.int32).max


def _estimator(estimator, filter=None, model=None, options=None) -> AbstractEstimator:
    """The estimator object of a name or object, with `model` / `options` swapped in."""
    if filter is not None:
        estimator = filter
    try:
        est = get_estimator(estimator)
    except ValueError:
        raise ValueError(
            f"filter must be one of {list(estimator_names())}, got {estimator!r}."
        ) from None
    if model is not None:
        if est.model is None:
            raise ValueError(f"the {est.name!r} estimator has no design model to replace.")
        if not isinstance(model, type(est.model)):
            raise ValueError(
                f"the {est.name!r} filter needs a {type(est.model).__name__}, got "
                f"{type(model).__name__}."
            )
        est = est.replace(model=model)
    if options is not None:
        if not isinstance(est, FilterEstimator):
            raise ValueError(f"the {est.name!r} estimator takes no filter options.")
        est = est.replace(options=options)
    return est


def required_columns(estimator: str | AbstractEstimator = "nd") -> tuple[str, ...]:
    """The columns a log needs for an estimator (name or object): `t`, then its signals."""
    return ("t", *_estimator(estimator).signal_names)


def output_columns(
    estimator: str | AbstractEstimator = "nd", *, keep_filtered: bool = False
) -> tuple[str, ...]:
    """Columns of the estimate table: t, the 7 `ESTIMATE_NAMES`, their _std, lam, lam_std
    for an estimator that has lambda (ND), and fit_ok (1/0, the model-fit verdict); with
    `keep_filtered` (smoothing) then `<name>_filt` of each estimate and _std column."""
    est = _estimator(estimator)
    cols = ("t", *_estimate_columns(est), "fit_ok")
    return cols + (tuple(f"{c}_filt" for c in _estimate_columns(est)) if keep_filtered else ())


def _estimate_columns(est: AbstractEstimator) -> tuple[str, ...]:
    # The columns that smoothing replaces.
    cols = (*ESTIMATE_NAMES, *(f"{n}_std" for n in ESTIMATE_NAMES))
    return cols + (("lam", "lam_std") if est.has_lambda else ())


def _smoothing(est: AbstractEstimator, smooth: bool, keep_filtered: bool):
    """(the filter estimator to run, whether to smooth): a smoothed estimator (`nd_rts`)
    runs as its filter with `smooth`."""
    if isinstance(est, SmoothedEstimator):
        est, smooth = est.filter, True
    if keep_filtered and not smooth:
        raise ValueError("keep_filtered (--keep-filtered) needs smooth=True (--smooth).")
    if smooth and est.model is None:
        raise ValueError(f"the {est.name!r} estimator has no filter to smooth; use nd or ls.")
    return est, smooth


def _moment_store(x0, smooth: bool, directory: str | None = None):
    """A context manager: the smoother's `MomentStore` in a temporary folder made in
    `directory` (None: the system's) and removed on leaving, or None."""
    return MomentStore(len(x0), directory) if smooth else contextlib.nullcontext()


def _smoothed_table(est, runner, cols, table, keep_filtered) -> np.ndarray:
    """The filter's table with the estimate columns smoothed (`_log_smoothing`), the
    filtered ones appended with `keep_filtered`; NaN from a diverged row on, as filtered."""
    us, _ = est.select_signals(cols)
    estimate, std, lam, lam_std = smooth_log(
        est, runner.store, np.asarray(us, float), length=runner.length, never=_NEVER,
        diverged_index=_NEVER if runner.diverged_row is None else runner.diverged_row,
    )  # fmt: skip
    index = [output_columns(est).index(c) for c in _estimate_columns(est)]
    # Column by column into the filter's own table (a 10^6-row log's tables are its memory).
    if keep_filtered:
        table = np.concatenate([table, table[:, index]], axis=1)
    values = [*estimate.T, *std.T] + ([lam, lam_std] if est.has_lambda else [])
    for j, column in zip(index, values, strict=True):
        table[:, j] = column
    if runner.diverged_row is not None:
        table[runner.diverged_row :, index] = np.nan
    return table


def _wheel_radius(est: AbstractEstimator) -> float:
    """Rw [m] of the estimator's vehicle (for the rpm check); the default car's if none."""
    vehicle = getattr(est.model, "vehicle", None)
    if vehicle is None:
        vehicle = getattr(est, "vehicle", None)
    return float((VehicleParams() if vehicle is None else vehicle).Rw)


# ---------------------------------------------------------------- validation


class _Validator:
    """Checks consecutive blocks of a log and fills missing inputs (state across blocks)."""

    def __init__(self, inputs, *, Rw, check_units, where):
        self.inputs = tuple(inputs)
        self.Rw = float(Rw)
        self.check_units = check_units
        self.where = where  # row index (0-based, whole log) -> "line 7" / "row 5"
        self.last_t = None
        self.last_input = {c: math.nan for c in self.inputs}
        self.rows = 0
        # The largest of the blocks' median sample intervals [s] (NaN before two rows): the
        # interval the filter's prediction sub-steps are set for (`at_interval`); a median,
        # so that a gap in the logging does not multiply the cost of the whole log.
        self.interval = math.nan

    def block(self, cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        start = self.rows
        t = cols["t"]
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise ValueError(f"{self.where(start + bad[0])}: the time t is empty or not finite.")

        def message(i, t_i, t_before):
            return (
                f"{self.where(start + i)}: time t = {t_i!r} is not after the previous row's "
                f"t = {t_before!r}; t must be strictly increasing (sort the log, drop "
                "duplicate rows)."
            )

        check_increasing("t", t, previous=self.last_t, message=message)
        out = dict(cols)
        for c in self.inputs:
            x = np.array(cols[c], float)
            missing = ~np.isfinite(x)
            if missing.any():
                if missing[0] and not math.isfinite(self.last_input[c]):
                    first = int(np.argmax(~missing)) if (~missing).any() else len(x)
                    raise ValueError(
                        f"{self.where(start)}: the input {c!r} is empty in the first row "
                        f"(first present at {self.where(start + first)}); inputs can be "
                        "held but not invented: drop the leading rows or fill them."
                    )
                # Zero-order hold of the last present value.
                idx = np.where(missing, 0, np.arange(len(x)))
                np.maximum.accumulate(idx, out=idx)
                filled = x[idx]
                lead = missing & (np.cumsum(~missing) == 0)
                filled[lead] = self.last_input[c]
                x = filled
            self.last_input[c] = float(x[-1])
            out[c] = x
        if self.check_units:
            self._units(out, start)
        steps = np.diff(t if self.last_t is None else np.concatenate([[self.last_t], t]))
        if steps.size:
            self.interval = float(np.fmax(self.interval, np.median(steps)))
        self.last_t = float(t[-1])
        self.rows += len(t)
        return out

    def _units(self, cols, start):
        hint = " (pass check_units=False / --no-unit-check if the values are right)"

        def first_beyond(values, limit):
            big = np.flatnonzero(np.abs(values) > limit)
            return None if big.size == 0 else int(big[0])

        i = first_beyond(cols["delta"], MAX_DELTA) if "delta" in cols else None
        if i is not None:
            raise ValueError(
                f"{self.where(start + i)}: delta = {float(cols['delta'][i])!r} is beyond "
                f"+-{MAX_DELTA} rad at the road wheel; it looks like degrees (multiply by "
                f"pi/180) or a steering-wheel angle (divide by the steering ratio){hint}."
            )
        for c in ("omega_f", "omega_r"):
            i = first_beyond(cols[c] * self.Rw, MAX_WHEEL_SPEED) if c in cols else None
            if i is not None:
                w = float(cols[c][i])
                raise ValueError(
                    f"{self.where(start + i)}: {c} = {w!r} rad/s means a wheel surface speed "
                    f"of {abs(w) * self.Rw:.0f} m/s (Rw = {self.Rw} m); it looks like rpm "
                    f"(multiply by 2 pi/60 = 0.10472){hint}."
                )
        i = first_beyond(cols["r"], MAX_YAW_RATE) if "r" in cols else None
        if i is not None:
            raise ValueError(
                f"{self.where(start + i)}: yaw rate r = {float(cols['r'][i])!r} is beyond "
                f"+-{MAX_YAW_RATE} rad/s; it looks like deg/s (multiply by pi/180){hint}."
            )


def _too_few(rows: int, source: str) -> None:
    if rows < MIN_ROWS:
        raise ValueError(f"{source} has {rows} data rows; estimation needs at least {MIN_ROWS}.")


# ---------------------------------------------------------------- the start and the filter


def _start(est: AbstractEstimator, first, x0, P0, start):
    """The prior (x0, P0): the estimator's `log_prior` of the first row, or the given one."""
    vx0 = start.get("vx0")
    if vx0 is not None and not (math.isfinite(float(vx0)) and float(vx0) > 0):
        # Named as the caller's, not blamed on the log's first row.
        raise ValueError(f"vx0 = {vx0} m/s (the start speed you passed) must be > 0: the "
                         "filters need a moving car; pass the speed at the first row.")  # fmt: skip
    guess_x0, guess_P0 = est.log_prior(first, **start)
    if guess_x0 is None:  # an estimator without a prior (the kinematic)
        return None, None
    x0 = guess_x0 if x0 is None else np.asarray(x0, float)
    P0 = guess_P0 if P0 is None else np.asarray(P0, float)
    n = guess_x0.shape[0]
    if x0.shape != (n,) or P0.shape != (n, n):
        raise ValueError(f"x0 must have shape ({n},) and P0 ({n}, {n}) for the {est.name!r} "
                         f"filter, got {x0.shape} and {P0.shape}.")  # fmt: skip
    if not np.all(np.isfinite(x0)) or not np.all(np.isfinite(P0)):
        raise ValueError("x0 and P0 must be finite.")
    if not np.allclose(P0, P0.T) or np.any(np.linalg.eigvalsh(0.5 * (P0 + P0.T)) <= 0):
        raise ValueError("P0 must be symmetric positive definite.")
    return x0, P0


def _run_chunk(est, state, ts, us, zs, valid, moments=False):
    if moments:  # the smoother's forward pass: the same filter, and its moments (packed)
        full = dataclasses.replace(est.options, full_covariance=True)
        state, result, prediction = _run_steps(est.model, state, ts, us, zs, full, valid,
                                               transition=True)  # fmt: skip
        packed = pack_moments(FilterMoments(result.x, result.P, *prediction))
    else:
        state, result = run_steps(est.model, state, ts, us, zs, options=est.options, valid=valid)
    # Only the reported columns leave the program: XLA drops the rest of the result.
    run = est.as_run(result)
    # The normalised innovations and the NIS for the model-fit monitor.
    S_diag = jnp.diagonal(result.innovation_cov, axis1=1, axis2=2)
    nu = result.innovation / jnp.sqrt(jnp.maximum(S_diag, jnp.finfo(S_diag.dtype).tiny))
    fit = (nu, result.nis)
    if moments:
        return state, run.estimate, run.std, run.lam, run.lam_std, fit, packed
    return state, run.estimate, run.std, run.lam, run.lam_std, fit


# Its traced program is kept with the persistent cache (`persistent_program`): a later
# `vke estimate` of the same filter configuration skips tracing it.
_chunk_program = persistent_program(_run_chunk)


def _checked_data(cols):
    """The log's columns that the model-fit monitor's data checks read."""
    keys = ("omega_f", "omega_r", "r", "ax", "ay", "Tb")
    return {c: cols[c] for c in keys if c in cols}


class _DataCheck:
    """The model-fit monitor's data checks (units, signs, time base) over a whole log, block
    by block, before the filter runs: a likely cause they name concerns every row."""

    def __init__(self, est: AbstractEstimator):
        self.monitor = FitMonitor((), wheel_radius=_wheel_radius(est), margin=1.0)

    def block(self, cols: dict[str, np.ndarray]) -> None:
        self.monitor.block(cols["t"], _checked_data(cols), None, None)

    def causes(self) -> tuple[str, ...]:
        return self.monitor.causes()


class _Runner:
    """Runs an estimator over consecutive blocks of a log (a filter carrying its state)."""

    def __init__(self, est: AbstractEstimator, x0, P0, fit_margin=None, *, length=PIECE):
        if not isinstance(est, FilterEstimator) and est.model is not None:
            raise ValueError(
                f"the {est.name!r} estimator has a design model but is not a FilterEstimator; "
                "logs run filter estimators (carrying their state across chunks) and "
                "estimators without a model."
            )
        self.est = est
        self.x0, self.P0 = x0, P0
        self.length = length  # the filter runs pieces of this many samples (one program)
        self.state = None
        # For the smoother: a `MomentStore` that receives the forward pass's moments.
        self.store = None
        self.rows = 0
        self.diverged_row = None
        self.diverged_time = None
        self.diverged_reason = None
        names = () if est.model is None else tuple(est.model.measurement_names)
        margin = default_fit_margin(est.model) if fit_margin is None else fit_margin
        self.monitor = FitMonitor(names, wheel_radius=_wheel_radius(est), margin=margin)
        # Set before the run when the data checks of the whole log name a likely cause (a
        # unit, sign or time-base error concerns every row): then fit_ok is 0 everywhere.
        self.misfit_everywhere = False
        if est.model is not None:
            # What `run_filter` checks of the model, once for the whole log.
            model_bounds(est.model, est.options)
            check_covariance("Q (process noise)", est.model.process_noise(), definite=False)
            check_covariance("R (measurement noise)", est.model.measurement_noise())

    def _table(self, t, estimate, std, lam, lam_std, fit_ok) -> np.ndarray:
        n = len(t)
        parts = [t[:, None], np.asarray(estimate)[:n], np.asarray(std)[:n]]
        if self.est.has_lambda:
            parts += [np.asarray(lam)[:n, None], np.asarray(lam_std)[:n, None]]
        parts.append(np.asarray(fit_ok, float)[:n, None])
        # A fresh (writable) array: the diverged rows are set to NaN in place.
        return np.concatenate(parts, axis=1)

    def _data(self, cols):
        return _checked_data(cols)

    def mark_misfit_everywhere(self, causes: tuple[str, ...]) -> None:
        """The data checks of the whole log (`_DataCheck`, run before the filter) named
        these likely causes: a filter's fit_ok is then 0 on every row."""
        self.misfit_everywhere = bool(causes) and self.est.model is not None

    def fit(self) -> FitReport:
        """The model-fit verdict on the rows run so far."""
        return self.monitor.report(f"the {self.est.name} design model")

    def _piece(self, t, us, zs, a, b):
        """(ts, us, zs, valid) of rows a:b padded to `length` samples (one program)."""
        pad = self.length - (b - a)
        ts, us, zs = t[a:b], us[a:b], zs[a:b]
        if pad > 0:
            # The last time (dt = 0) and input, no measurement: a harmless no-op sample.
            ts = np.concatenate([ts, np.full(pad, ts[-1])])
            us = np.concatenate([us, np.repeat(us[-1:], pad, axis=0)])
            zs = np.concatenate([zs, np.full((pad, zs.shape[1]), np.nan)])
        return ts, us, zs, np.arange(self.length) < b - a

    def block(self, cols: dict[str, np.ndarray]) -> np.ndarray:
        """The estimate table (n, k) of the next n rows of the log (validated columns)."""
        t = cols["t"]
        n = len(t)
        start = self.rows
        self.rows += n
        if self.est.model is None:
            run = self.est.run(t, cols, None, None)
            self.monitor.block(t, self._data(cols), None, None)
            not_judged = np.full(n, np.nan)  # no innovations: fit_ok empty
            return self._table(t, run.estimate, run.std, run.lam, run.lam_std, not_judged)
        if self.diverged_row is not None:
            width = len(ESTIMATE_NAMES) * 2 + (2 if self.est.has_lambda else 0)
            self.monitor.block(t, self._data(cols), None, None)  # the data checks only
            return np.column_stack([t, np.full((n, width), np.nan), np.zeros(n)])
        us, zs = (
            np.stack([np.asarray(cols[c], float) for c in names], -1)
            for names in (self.est.model.input_names, self.est.model.measurement_names)
        )
        if self.state is None:
            self.state = init_state(self.x0, self.P0, t[0], us[0], never=_NEVER)
        # Every piece of `length` samples, dispatched before any result is read (JAX runs
        # them while the host pads the next); the state carries from piece to piece.
        pieces = []
        for a in range(0, n, self.length):
            piece = self._piece(t, us, zs, a, min(a + self.length, n))
            before = self.state
            if self.store is None:
                self.state, estimate, std, lam, lam_std, (nu, nis) = _chunk_program(
                    self.est, before, *piece
                )
            else:
                self.state, estimate, std, lam, lam_std, (nu, nis), moments = _chunk_program(
                    self.est, before, *piece, moments=True
                )
                self.store.append(moments, min(self.length, n - a))
            pieces.append((a, before, piece, (estimate, std, lam, lam_std, nu, nis)))

        def rows(k):  # output k of the pieces, their padding dropped: (n, ...)
            if pieces[0][3][k] is None:
                return None
            return np.concatenate([np.asarray(out[k])[: n - a] for a, _, _, out in pieces])

        estimate, std, lam, lam_std, nu, nis = (rows(k) for k in range(6))
        diverged = bool(self.state.diverged)
        # The innovations after a divergence (against a held estimate) say nothing of the
        # log: the monitor judges the rows before it, and only the data of the rest.
        i = int(self.state.diverged_index) - start if diverged else n
        data = self._data(cols)
        present = np.isfinite(np.asarray(zs)[:i])
        fit_ok = self.monitor.block(t[:i], {c: v[:i] for c, v in data.items()},
                                    np.asarray(nu)[:i], present, np.asarray(nis)[:i])  # fmt: skip
        if i < n:
            self.monitor.block(t[i:], {c: v[i:] for c, v in data.items()}, None, None)
        fit_ok = np.concatenate([fit_ok, np.zeros(n - i, bool)])
        if self.misfit_everywhere:
            fit_ok = np.zeros(n, bool)
        table = self._table(t, estimate, std, lam, lam_std, fit_ok)
        if diverged:
            self.diverged_row = int(self.state.diverged_index)
            table[i:, 1:-1] = np.nan
            table[i:, -1] = 0.0
            self.diverged_time = float(t[i])
            # The state just before the diverged sample (the same compiled program, the
            # later samples marked invalid), then that sample's step checked part by part.
            a, before, (ts, us_p, zs_p, _), _ = pieces[i // self.length]
            last_good, *_ = _chunk_program(self.est, before, ts, us_p, zs_p,
                                       np.arange(self.length) < i - a)  # fmt: skip
            self.diverged_reason = divergence_reason(
                self.est.model, last_good, t[i], us[i], zs[i], options=self.est.options
            )
        return table


class LogEstimate(eqx.Module):
    """Estimates on a log (NumPy arrays).

    Attributes:
        columns: names of the table's columns (`output_columns`).
        table: (T, k) the estimates, one row per log row (SI units, NaN where none).
        estimator: the estimator's name ("nd", "ls", "kinematic", ...).
        x0, P0: the prior used, (n,) and (n, n) (None without a model).
        diverged_row: index of the first diverged row (estimates NaN from there), or None.
        diverged_time: the time t [s] of that row, or None.
        diverged_reason: which health check failed there and the likely trigger, or None.
        fit: the model-fit verdict (`evaluation.diagnostics.FitReport`), or None.
    """

    columns: tuple
    table: np.ndarray
    estimator: str
    x0: np.ndarray | None
    P0: np.ndarray | None
    diverged_row: int | None
    diverged_time: float | None = None
    diverged_reason: str | None = None
    fit: FitReport | None = None

    def column(self, name: str) -> np.ndarray:
        """One column of the table by name, (T,)."""
        return self.table[:, self.columns.index(name)]

    def to_dict(self) -> dict[str, np.ndarray]:
        """{column: (T,) array}."""
        return {c: self.table[:, i] for i, c in enumerate(self.columns)}

    def to_pandas(self):
        """The table as a pandas DataFrame (needs pandas)."""
        import pandas as pd

        return pd.DataFrame(self.to_dict())


class LogRun(NamedTuple):
    """What `estimate_csv` did.

    Attributes:
        rows: data rows of the log (and of the written table).
        columns: the written columns (`output_columns`).
        diverged_row: index of the first diverged row (its cells empty from there), or None.
        x0, P0: the prior used, (n,) and (n, n) (None without a model).
        kept: (K, len(columns)) every `keep_every`-th row of the table (for a plot).
        diverged_time, diverged_reason: when and why it diverged (None if it did not).
        fit: the model-fit verdict (`evaluation.diagnostics.FitReport`).
    """

    rows: int
    columns: tuple[str, ...]
    diverged_row: int | None
    x0: np.ndarray | None
    P0: np.ndarray | None
    kept: np.ndarray
    diverged_time: float | None = None
    diverged_reason: str | None = None
    fit: FitReport | None = None


def estimate(
    data,
    *,
    estimator: str | AbstractEstimator = "nd",
    filter: str | AbstractEstimator | None = None,
    model=None,
    options: FilterOptions | None = None,
    x0=None,
    P0=None,
    chunk_size: int | None = None,
    check_units: bool = True,
    fit_margin: float | None = None,
    smooth: bool = False,
    keep_filtered: bool = False,
    **start,
) -> LogEstimate:
    """Run an estimator on a log held in memory.

    Args:
        data: {column: (T,) array} or a pandas DataFrame with the columns of
            `required_columns(estimator)` (SI units, extra columns ignored; NaN = missing).
        estimator: an estimator object or a registered name (default "nd").
        filter: the old name of `estimator` (wins when given).
        model: a design model to run instead of the estimator's (same type).
        options: filter options instead of the estimator's.
        x0, P0: the prior, (n,) and (n, n); default the estimator's `log_prior`.
        chunk_size: run in chunks of this many rows carrying the filter state (None: one
            run); the numbers equal the unchunked run.
        check_units: reject values that look like degrees, rpm or deg/s.
        fit_margin: how far over its chi-square bound a window of innovations may go
            before the model-fit check marks it (default
            `evaluation.diagnostics.default_fit_margin` of the model).
        smooth: write the fixed-interval (RTS) smoothed estimates in the same columns,
            their _std from the smoothed covariance (`filters.smoother`; a smoothed
            estimator such as "nd_rts" smooths anyway). fit_ok stays the filter's verdict.
        keep_filtered: with `smooth`, add the filter's values as `<name>_filt` columns.
        **start: keywords of the estimator's `log_prior` (vx0, vy0, r0, lam0, var_vx, ...).

    Returns:
        A `LogEstimate`.

    Raises:
        ValueError: an unknown estimator ("filter must be one of ..."), or naming the column
            or row of a bad log (see the module docstring).

    Example:
        >>> est = estimate({"t": t, "delta": delta, "omega_f": wf, "omega_r": wr,
        ...                 "r": r, "ax": ax, "ay": ay})  # doctest: +SKIP
        >>> est.column("vx")  # doctest: +SKIP
    """
    est = _estimator(estimator, filter, model, options)
    name = est.name
    est, smooth = _smoothing(est, smooth, keep_filtered)
    if chunk_size is not None and chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}.")
    needed = required_columns(est)
    cols = as_columns(data, needed)
    _too_few(len(cols["t"]), "the log")
    validator = _Validator(est.input_names, Rw=_wheel_radius(est), check_units=check_units,
                           where=lambda i: f"row {i}")  # fmt: skip
    cols = validator.block(cols)
    est = est.at_interval(validator.interval)
    first = {c: cols[c][0] for c in needed}
    x0, P0 = _start(est, first, x0, P0, start)
    T = len(cols["t"])
    step = T if chunk_size is None else min(chunk_size, T)
    runner = _Runner(est, x0, P0, fit_margin)
    check = _DataCheck(est)
    check.block(cols)
    runner.mark_misfit_everywhere(check.causes())
    with _moment_store(x0, smooth) as runner.store:
        parts = [runner.block({c: v[i : i + step] for c, v in cols.items()})
                 for i in range(0, T, step)]  # fmt: skip
        table = np.concatenate(parts)
        del parts
        if smooth:
            table = _smoothed_table(est, runner, cols, table, keep_filtered)
    columns = output_columns(est, keep_filtered=keep_filtered)
    return LogEstimate(columns, table, name, x0, P0,
                       runner.diverged_row, runner.diverged_time, runner.diverged_reason,
                       runner.fit())  # fmt: skip


def _write_table(handle, table: np.ndarray) -> None:
    """Write a float table as CSV rows: what `io.tables.write_rows` writes (repr of each
    float, an empty cell for NaN/inf, csv's \\r\\n line ends), one format per row."""
    finite = np.isfinite(table)
    # A column without a finite cell (an output the estimator does not give, e.g. lam for
    # ls) is an empty cell in the row format, so its rows still take the one-format path.
    empty = ~finite.any(axis=0)
    line = ",".join(["" if e else "%r" for e in empty.tolist()]) + "\r\n"
    rows = table[:, ~empty].tolist()
    ok = finite[:, ~empty].all(axis=1)
    if ok.all():
        handle.write("".join([line % tuple(r) for r in rows]))
        return
    cells = zip(rows, table.tolist(), ok.tolist(), strict=True)
    handle.write("".join([line % tuple(r) if k else ",".join(map(format_cell, full)) + "\r\n"
                          for r, full, k in cells]))  # fmt: skip


def estimate_csv(
    path: str,
    out: str,
    *,
    estimator: str | AbstractEstimator = "nd",
    filter: str | AbstractEstimator | None = None,
    model=None,
    options: FilterOptions | None = None,
    x0=None,
    P0=None,
    chunk_size: int = DEFAULT_CHUNK,
    check_units: bool = True,
    keep_every: int | None = None,
    fit_margin: float | None = None,
    smooth: bool = False,
    keep_filtered: bool = False,
    **start,
) -> LogRun:
    """Stream a CSV log through an estimator and write the estimates as CSV.

    The file is validated completely first (a bad file fails before any work); then it is
    read, filtered and written `chunk_size` rows at a time, so memory does not grow with the
    log. Output columns: `output_columns(estimator)`, full float64 precision, empty = NaN.

    Args:
        path: the log CSV. out: the estimates CSV to write.
        keep_every: also return every k-th output row (for a plot); default: about 20000 rows.
        Others: as `estimate` (`chunk_size` >= 1 rows, default `DEFAULT_CHUNK`). With
            `smooth` the validated log and the estimates are held in memory (the backward
            pass needs the whole record; (T, columns) numbers, never T covariances) and
            written at the end.

    Returns:
        A `LogRun` (rows, columns, diverged_row, x0, P0, kept, diverged_time,
        diverged_reason, fit).

    Raises:
        ValueError: as `estimate`, naming the line of the file.
    """
    est = _estimator(estimator, filter, model, options)
    est, smooth = _smoothing(est, smooth, keep_filtered)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}.")
    needed = required_columns(est)
    Rw = _wheel_radius(est)

    def where(i):
        return f"line {i + 2}"

    validator = _Validator(est.input_names, Rw=Rw, check_units=check_units, where=where)
    check = _DataCheck(est)
    first = None
    held_blocks = []  # the validated blocks, while short enough to keep (not read twice)
    for block in csv_blocks(path, needed, chunk_size):
        block = validator.block(block)
        check.block(block)
        if first is None:
            first = {c: block[c][0] for c in needed}
        if held_blocks is not None:
            held_blocks.append(block)
            if validator.rows > HOLD_ROWS:
                held_blocks = None  # a long log: read again, memory stays one block
    rows = validator.rows
    _too_few(rows, f"log file {path!r}")
    est = est.at_interval(validator.interval)
    x0, P0 = _start(est, first, x0, P0, start)
    keep_every = max(1, rows // 20_000) if keep_every is None else int(keep_every)
    validator = _Validator(est.input_names, Rw=Rw, check_units=False, where=where)
    runner = _Runner(est, x0, P0, fit_margin)
    runner.mark_misfit_everywhere(check.causes())
    columns = output_columns(est, keep_filtered=keep_filtered)
    kept = []
    held = []  # with smooth: (validated block, filtered table) until the backward pass
    # Atomic: a failure mid-log leaves no truncated CSV (nor overwrites a good one).
    # The smoother's moments beside the output (on the disk it is written to, not a /tmp
    # that may be in memory).
    store = _moment_store(x0, smooth, os.path.dirname(os.path.abspath(out)))
    # One writer thread: a block's rows are formatted and written while the filter runs the
    # next block (XLA computes without holding the GIL). Its executor exits before the
    # atomic file, so a failure still leaves nothing half-written.
    with store as runner.store, atomic_open(out, newline="") as handle, \
            ThreadPoolExecutor(1) as writer:  # fmt: skip
        write_rows(handle, [columns])
        if held_blocks is None:
            blocks = (validator.block(b) for b in csv_blocks(path, needed, chunk_size))
        else:
            held_blocks.reverse()  # popped in order: each block is freed once written
            blocks = (held_blocks.pop() for _ in range(len(held_blocks)))
        written = None
        for cols in blocks:
            start_row = runner.rows
            table = runner.block(cols)
            if smooth:
                held.append(({c: cols[c] for c in ("t", *est.signal_names)}, table))
                continue
            if written is not None:
                written.result()  # in order, and a failed write stops the run
            written = writer.submit(_write_table, handle, table)
            offset = (-start_row) % keep_every
            kept.append(table[offset::keep_every])
        if written is not None:
            written.result()
        if smooth:
            cols = {c: np.concatenate([b[c] for b, _ in held]) for c in held[0][0]}
            table = np.concatenate([t for _, t in held])
            del held  # before the backward pass: the blocks exist once, concatenated
            table = _smoothed_table(est, runner, cols, table, keep_filtered)
            for i in range(0, rows, chunk_size):
                _write_table(handle, table[i : i + chunk_size])
            kept.append(table[::keep_every])
    return LogRun(rows, columns, runner.diverged_row, x0, P0, np.concatenate(kept),
                  runner.diverged_time, runner.diverged_reason, runner.fit())  # fmt: skip


def default_output_path(log_path: str) -> str:
    """`<log>_estimate.csv` next to the log."""
    root, _ = os.path.splitext(log_path)
    return root + "_estimate.csv"


__all__ = [
    "DEFAULT_CHUNK",
    "MIN_ROWS",
    "LogEstimate",
    "LogRun",
    "default_output_path",
    "estimate",
    "estimate_csv",
    "output_columns",
    "required_columns",
]
