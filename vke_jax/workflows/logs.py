"""Estimation on recorded logs: read and validate a sensor log, run a filter, write estimates.

A log is a table with a header (CSV file, mapping of arrays, or pandas DataFrame), SI units,
columns in any order (extra columns ignored):

- ``t`` [s] sample times, strictly increasing (need not be uniform);
- ``delta`` [rad] steer angle (an input);
- ``omega_f``, ``omega_r`` [rad/s] wheel speeds (inputs of the ND filter and of the
  kinematic estimator, measurements of the LS filter);
- ``r`` [rad/s] yaw rate, ``ax``, ``ay`` [m/s^2] accelerations (measurements);
- ``Tb`` [N m] brake torque, only for the LS filter (an input).

An empty cell (or NaN) in a measurement column is a missing measurement: the filter skips it.
Blank lines (every cell empty) are skipped.
An input cannot be missing: an empty input cell holds the last present value of that input
(zero-order hold, as the filter holds inputs between samples); an input missing in the first
row is an error. Inputs: ``delta`` and ``Tb`` (LS); ``delta``, ``omega_f``, ``omega_r`` (ND,
kinematic).

A log has no true initial state. The filters start from the data (`log_initial_state`):
vx0 = Rw (omega_f + omega_r)/2 and r0 = r of the first row, vy0 = 0, lambda0 = 1, with the
prior variances `LOG_PRIOR_VAR` (vx, vy: 1 m^2/s^2, r: 0.01 rad^2/s^2, lambda: 1; the ND
suspension states: 1, the rates' physical range; the LS wheel speeds: 1 rad^2/s^2,
the LS force chains: the thesis' 1e6). Every one of these is a keyword of `estimate`.

Long logs are processed in chunks of `chunk_size` rows carrying (x, P) across chunks: each
chunk after the first is prefixed with the previous chunk's last sample, with no measurement,
so that the filter predicts from that time with that input held; the result equals the
unchunked run. `estimate_csv` streams a CSV file: it validates the whole file first (so a bad
file fails before any work), then reads, filters and writes one chunk at a time.

If the filter diverges, the estimates from the first diverged row on are NaN and
`LogEstimate.diverged_row` says where.
"""

import csv
import dataclasses
import math
import os
from collections.abc import Iterator, Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..estimators import DEFAULT_ND_OPTIONS, default_nd_model
from ..filters.ekf import FilterOptions, run_filter
from ..filters.models.kinematic import kinematic_estimate
from ..filters.models.linear_stochastic import THESIS_P0, LinearStochasticModel
from ..filters.models.nonlinear_deterministic import NonlinearDeterministicModel

FILTERS = ("nd", "ls", "kinematic")
ESTIMATE_NAMES = ("vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr")
MEASUREMENT_COLUMNS = {"nd": ("r", "ax", "ay"), "ls": ("r", "omega_f", "omega_r", "ax", "ay"),
                       "kinematic": ("r",)}  # fmt: skip
INPUT_COLUMNS = {"nd": ("delta", "omega_f", "omega_r"), "ls": ("delta", "Tb"),
                 "kinematic": ("delta", "omega_f", "omega_r")}  # fmt: skip
# Prior variances of the log start (SI units squared).
LOG_PRIOR_VAR = {"vx": 1.0, "vy": 1.0, "r": 0.01, "lam": 1.0, "omega": 1.0,
                 "suspension": 1.0, "force": THESIS_P0}  # fmt: skip
MIN_ROWS = 10
DEFAULT_CHUNK = 20_000
# Unit checks: beyond these a log is almost surely in other units.
MAX_DELTA = 1.0  # rad (57 deg at the road wheel)
MAX_WHEEL_SPEED = 150.0  # m/s of wheel surface speed (540 km/h): more looks like rpm
MAX_YAW_RATE = 5.0  # rad/s: more looks like deg/s


def required_columns(filter_kind: str) -> tuple[str, ...]:
    """The columns a log needs for a filter ("nd", "ls" or "kinematic"), `t` first."""
    _check_kind(filter_kind)
    cols = ("t", *INPUT_COLUMNS[filter_kind], *MEASUREMENT_COLUMNS[filter_kind])
    return tuple(dict.fromkeys(cols))


def output_columns(filter_kind: str) -> tuple[str, ...]:
    """Columns of the estimate table: t, the 7 estimates, their _std, and lam, lam_std (ND)."""
    _check_kind(filter_kind)
    cols = ("t", *ESTIMATE_NAMES, *(f"{n}_std" for n in ESTIMATE_NAMES))
    return cols + (("lam", "lam_std") if filter_kind == "nd" else ())


def _check_kind(filter_kind: str) -> None:
    if filter_kind not in FILTERS:
        raise ValueError(f"filter must be one of {list(FILTERS)}, got {filter_kind!r}.")


# ---------------------------------------------------------------- validation


class _Validator:
    """Checks consecutive blocks of a log and fills missing inputs (state across blocks)."""

    def __init__(self, filter_kind, *, Rw, check_units, where):
        self.kind = filter_kind
        self.Rw = float(Rw)
        self.check_units = check_units
        self.where = where  # row index (0-based, whole log) -> "line 7" / "row 5"
        self.last_t = None
        self.last_input = {c: math.nan for c in INPUT_COLUMNS[filter_kind]}
        self.rows = 0

    def block(self, cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        start = self.rows
        t = cols["t"]
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise ValueError(f"{self.where(start + bad[0])}: the time t is empty or not finite.")
        prev = np.concatenate([[self.last_t], t[:-1]]) if self.last_t is not None else t[:-1]
        later = t if self.last_t is not None else t[1:]
        bad = np.flatnonzero(later <= prev)
        if bad.size:
            i = int(bad[0]) + (0 if self.last_t is not None else 1)
            raise ValueError(
                f"{self.where(start + i)}: time t = {float(t[i])!r} is not after the previous "
                f"row's t = {float(prev[bad[0]])!r}; t must be strictly increasing (sort the log, "
                "drop duplicate rows)."
            )
        out = dict(cols)
        for c in INPUT_COLUMNS[self.kind]:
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
        self.last_t = float(t[-1])
        self.rows += len(t)
        return out

    def _units(self, cols, start):
        hint = " (pass check_units=False / --no-unit-check if the values are right)"
        delta = cols["delta"]
        big = np.flatnonzero(np.abs(delta) > MAX_DELTA)
        if big.size:
            raise ValueError(
                f"{self.where(start + big[0])}: delta = {float(delta[big[0]])!r} is beyond +-"
                f"{MAX_DELTA} rad at the road wheel; it looks like degrees (multiply by "
                f"pi/180) or a steering-wheel angle (divide by the steering ratio){hint}."
            )
        for c in ("omega_f", "omega_r"):
            if c not in cols:
                continue
            w = cols[c]
            big = np.flatnonzero(np.abs(w) * self.Rw > MAX_WHEEL_SPEED)
            if big.size:
                raise ValueError(
                    f"{self.where(start + big[0])}: {c} = {float(w[big[0]])!r} rad/s means a wheel "
                    f"surface speed of {abs(w[big[0]]) * self.Rw:.0f} m/s (Rw = {self.Rw} m); "
                    "it looks like rpm (multiply by 2 pi/60 = 0.10472){hint}."
                )
        r = cols["r"]
        big = np.flatnonzero(np.abs(r) > MAX_YAW_RATE)
        if big.size:
            raise ValueError(
                f"{self.where(start + big[0])}: yaw rate r = {float(r[big[0]])!r} is beyond +-"
                f"{MAX_YAW_RATE} rad/s; it looks like deg/s (multiply by pi/180){hint}."
            )


def _header_index(header: list[str], needed, source: str) -> dict[str, int]:
    names = [h.strip() for h in header]
    seen = set()
    for n in names:
        if n in needed and n in seen:
            raise ValueError(f"{source}: the column {n!r} appears twice in the header.")
        seen.add(n)
    missing = [c for c in needed if c not in names]
    if missing:
        raise ValueError(
            f"{source}: missing column(s) {missing}; a log needs {list(needed)} (SI units, "
            f"header row, any order); found {names}."
        )
    return {c: names.index(c) for c in needed}


def _parse_cell(text: str, column: str, where: str) -> float:
    text = text.strip()
    if text == "" or text.lower() in ("nan", "na"):
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ValueError(
            f"{where}: column {column!r} holds {text!r}, not a number (use SI units without "
            "unit suffixes; leave the cell empty for a missing value)."
        ) from None


def _csv_blocks(path: str, needed, chunk_rows: int) -> Iterator[dict[str, np.ndarray]]:
    """Raw (unvalidated) column blocks of a CSV file, `chunk_rows` rows each."""
    try:
        handle = open(path, newline="")
    except FileNotFoundError:
        raise ValueError(f"log file {path!r} does not exist.") from None
    except OSError as err:
        raise ValueError(f"cannot read log file {path!r}: {err.strerror}.") from None
    with handle:
        reader = csv.reader(handle)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"log file {path!r} is empty (it needs a header row).") from None
        except (csv.Error, UnicodeDecodeError) as err:
            raise ValueError(f"log file {path!r} is not a readable CSV file: {err}.") from None
        index = _header_index(header, needed, f"log file {path!r}")
        order = [(c, index[c]) for c in needed]
        width = max(index.values()) + 1
        buf = {c: [] for c in needed}
        line = 1
        try:
            for row in reader:
                line += 1
                if not row or all(not cell.strip() for cell in row):
                    continue  # a blank line (e.g. at the end of the file) carries nothing
                if len(row) < width:
                    raise ValueError(
                        f"line {line} of {path!r} has {len(row)} cells, fewer than the header says."
                    )
                for c, j in order:
                    buf[c].append(_parse_cell(row[j], c, f"line {line}"))
                if len(buf["t"]) == chunk_rows:
                    yield {c: np.asarray(v, float) for c, v in buf.items()}
                    buf = {c: [] for c in needed}
        except (csv.Error, UnicodeDecodeError) as err:
            raise ValueError(
                f"log file {path!r}, line {line}: not readable as CSV: {err}."
            ) from None
        if buf["t"]:
            yield {c: np.asarray(v, float) for c, v in buf.items()}


def _as_columns(data, needed) -> dict[str, np.ndarray]:
    """Columns of a mapping of arrays or a pandas DataFrame, as float arrays."""
    if hasattr(data, "columns") and hasattr(data, "to_numpy"):  # a pandas DataFrame
        names = [str(c) for c in data.columns]
        get = lambda c: data[c].to_numpy()  # noqa: E731
    elif isinstance(data, Mapping):
        names = [str(c) for c in data.keys()]
        get = lambda c: data[c]  # noqa: E731
    else:
        raise ValueError(
            "a log must be a mapping of column name -> array or a pandas DataFrame, got "
            f"{type(data).__name__}."
        )
    _header_index(names, needed, "log")
    cols, length = {}, None
    for c in needed:
        raw = np.asarray(get(c))
        if raw.ndim != 1:
            raise ValueError(f"log column {c!r} must be 1-D, got shape {raw.shape}.")
        if length is not None and raw.shape[0] != length:
            raise ValueError(f"log column {c!r} has {raw.shape[0]} rows, 't' has {length}.")
        length = raw.shape[0]
        try:
            cols[c] = np.asarray(raw, float)
        except (TypeError, ValueError):
            for i, v in enumerate(raw):
                try:
                    float(np.nan if v is None else v)
                except (TypeError, ValueError):
                    raise ValueError(
                        f"row {i}: column {c!r} holds {v!r}, not a number (use SI units; "
                        "NaN or None for a missing value)."
                    ) from None
            cols[c] = np.array([np.nan if v is None else float(v) for v in raw])
    return cols


def _too_few(rows: int, source: str) -> None:
    if rows < MIN_ROWS:
        raise ValueError(f"{source} has {rows} data rows; estimation needs at least {MIN_ROWS}.")


# ---------------------------------------------------------------- the start and the filter


def _model_for(filter_kind, model):
    if filter_kind == "kinematic":
        return None
    if model is None:
        return default_nd_model() if filter_kind == "nd" else LinearStochasticModel()
    want = NonlinearDeterministicModel if filter_kind == "nd" else LinearStochasticModel
    if not isinstance(model, want):
        raise ValueError(
            f"the {filter_kind!r} filter needs a {want.__name__}, got {type(model).__name__}."
        )
    return model


def log_initial_state(
    filter_kind: str,
    first_row: Mapping[str, float],
    *,
    Rw: float = 0.33,
    vx0: float | None = None,
    vy0: float = 0.0,
    r0: float | None = None,
    lam0: float = 1.0,
    var_vx: float = LOG_PRIOR_VAR["vx"],
    var_vy: float = LOG_PRIOR_VAR["vy"],
    var_r: float = LOG_PRIOR_VAR["r"],
    var_lam: float = LOG_PRIOR_VAR["lam"],
    var_suspension: float = LOG_PRIOR_VAR["suspension"],
    var_omega: float = LOG_PRIOR_VAR["omega"],
    var_force: float = LOG_PRIOR_VAR["force"],
) -> tuple[np.ndarray, np.ndarray]:
    """The prior (x0, P0) of a log from its first row (see the module docstring).

    Args:
        filter_kind: "nd" (8 states) or "ls" (17 states).
        first_row: {column: value} of the first row (omega_f, omega_r, r; missing r -> 0).
        Rw: wheel radius [m]. vx0 [m/s], vy0 [m/s], r0 [rad/s], lam0 [-]: overrides.
        var_*: prior variances [SI units squared].

    Returns:
        (x0 (n,), P0 (n, n)) as NumPy arrays.

    Example:
        >>> x0, P0 = log_initial_state("nd", {"omega_f": 75.0, "omega_r": 75.0, "r": 0.0})
    """
    wf, wr = float(first_row["omega_f"]), float(first_row["omega_r"])
    vx = Rw * (wf + wr) / 2.0 if vx0 is None else float(vx0)
    r_first = float(first_row.get("r", 0.0))
    r = (r_first if math.isfinite(r_first) else 0.0) if r0 is None else float(r0)
    if not (math.isfinite(vx) and vx > 0):
        raise ValueError(
            f"the start speed vx0 = {vx} m/s (from the first row's wheel speeds) must be > 0; "
            "the filters need a moving car: drop the standstill rows or pass vx0."
        )
    if filter_kind == "nd":
        x0 = np.array([vx, vy0, r, 0.0, 0.0, 0.0, 0.0, lam0])
        P0 = np.diag([var_vx, var_vy, var_r, *([var_suspension] * 4), var_lam])
    elif filter_kind == "ls":
        if not (math.isfinite(wf) and math.isfinite(wr)):
            raise ValueError("the first row needs both wheel speeds for the LS start.")
        x0 = np.concatenate([[vx, vy0, r, wf, wr], np.zeros(12)])
        P0 = np.diag([var_vx, var_vy, var_r, var_omega, var_omega, *([var_force] * 12)])
    else:
        raise ValueError(f"no initial state for filter {filter_kind!r} (use 'nd' or 'ls').")
    return x0, P0


def _signals(filter_kind, cols):
    if filter_kind == "nd":
        u = np.column_stack([cols["delta"], cols["omega_f"], cols["omega_r"]])
    else:
        u = np.column_stack([cols["delta"], cols["Tb"]])
    z = np.column_stack([cols[c] for c in MEASUREMENT_COLUMNS[filter_kind]])
    return u, z


@eqx.filter_jit
def _run_chunk(model, x0, P0, ts, us, zs, options):
    result = run_filter(model, x0, P0, ts, us, zs, options=options)
    return (result.x[-1], result.P[-1], result.outputs, result.outputs_std,
            result.diverged_index)  # fmt: skip


class _Runner:
    """Runs the filter over consecutive blocks, carrying (x, P), time and input across."""

    def __init__(self, filter_kind, model, options, x0, P0, chunk_size):
        self.kind = filter_kind
        self.model = model
        self.x = None if x0 is None else jnp.asarray(x0, float)
        self.P = None if P0 is None else jnp.asarray(P0, float)
        base = DEFAULT_ND_OPTIONS if filter_kind == "nd" else FilterOptions()
        base = base if options is None else options
        self.first_options = dataclasses.replace(base, full_covariance=True)
        # Later blocks: the same filter without the split start (constraints included).
        self.later_options = dataclasses.replace(
            base, splits=1, split_samples=0, full_covariance=True
        )
        self.split_rows = base.split_samples if base.splits > 1 else 0
        if chunk_size is not None and chunk_size <= self.split_rows:
            raise ValueError(
                f"chunk_size must exceed the split-update samples ({self.split_rows}), got "
                f"{chunk_size}."
            )
        self.chunk_size = chunk_size
        self.prev = None  # (t, u) of the last sample of the previous block
        self.rows = 0
        self.diverged_row = None

    def block(self, cols) -> np.ndarray:
        t = cols["t"]
        n = len(t)
        if self.kind == "kinematic":
            table = self._kinematic(cols)
            self.rows += n
            return table
        k = len(output_columns(self.kind)) - 1
        if self.diverged_row is not None:
            self.rows += n
            return np.column_stack([t, np.full((n, k), np.nan)])
        u, z = _signals(self.kind, cols)
        ts = t
        if self.prev is not None:
            # Predict from the previous block's last sample (its input held), no update there.
            ts = np.concatenate([[self.prev[0]], t])
            u = np.concatenate([self.prev[1][None], u])
            z = np.concatenate([np.full((1, z.shape[1]), np.nan), z])
        head = 1 if self.prev is not None else 0
        length = len(ts)
        target = self.chunk_size + head if self.chunk_size is not None else length
        if self.prev is not None and length < target:
            # Pad the last block to the usual size (one compiled program): tiny steps after
            # the end, no measurements; their outputs are dropped.
            pad = target - length
            step = 1e-6 * float(np.min(np.diff(ts))) if length > 1 else 1e-9
            ts = np.concatenate([ts, ts[-1] + step * np.arange(1, pad + 1)])
            u = np.concatenate([u, np.repeat(u[-1:], pad, axis=0)])
            z = np.concatenate([z, np.full((pad, z.shape[1]), np.nan)])
        options = self.first_options if self.prev is None else self.later_options
        x_last, P_last, y, y_std, div_index = _run_chunk(self.model, self.x, self.P, ts, u, z,
                                                         options)  # fmt: skip
        y = np.asarray(y)[head : head + n]
        y_std = np.asarray(y_std)[head : head + n]
        div = int(div_index) - head
        if div < n:
            self.diverged_row = self.rows + max(div, 0)
            y[max(div, 0) :] = np.nan
            y_std[max(div, 0) :] = np.nan
        self.x, self.P = x_last, P_last
        self.prev = (float(t[-1]), u[head + n - 1])
        self.rows += n
        if self.kind == "nd":
            lam, lam_std = y[:, 7:8], y_std[:, 7:8]
            return np.column_stack([t, y[:, :7], y_std[:, :7], lam, lam_std])
        return np.column_stack([t, y, y_std])

    def _kinematic(self, cols):
        vxy = np.asarray(
            kinematic_estimate(jnp.asarray(cols["delta"]), jnp.asarray(cols["omega_f"]),
                               jnp.asarray(cols["omega_r"]), jnp.asarray(cols["r"]))
        )  # fmt: skip
        n = len(cols["t"])
        nan = np.full((n, 5), np.nan)
        return np.column_stack([cols["t"], vxy, nan, np.full((n, 7), np.nan)])


class LogEstimate(eqx.Module):
    """Estimates on a log (NumPy arrays).

    Attributes:
        columns: names of the table's columns (`output_columns`).
        table: (T, k) the estimates, one row per log row.
        filter: "nd", "ls" or "kinematic".
        x0, P0: the prior used (None for kinematic).
        diverged_row: index of the first diverged row (estimates NaN from there), or None.
    """

    columns: tuple
    table: np.ndarray
    filter: str
    x0: np.ndarray | None
    P0: np.ndarray | None
    diverged_row: int | None

    def column(self, name: str) -> np.ndarray:
        """One column of the table by name."""
        return self.table[:, self.columns.index(name)]

    def to_dict(self) -> dict[str, np.ndarray]:
        """{column: (T,) array}."""
        return {c: self.table[:, i] for i, c in enumerate(self.columns)}

    def to_pandas(self):
        """The table as a pandas DataFrame (needs pandas)."""
        import pandas as pd

        return pd.DataFrame(self.to_dict())


def _start(filter_kind, first, model, x0, P0, start):
    if filter_kind == "kinematic":
        return None, None
    Rw = float(model.vehicle.Rw)
    guess_x0, guess_P0 = log_initial_state(filter_kind, first, Rw=Rw, **start)
    x0 = guess_x0 if x0 is None else np.asarray(x0, float)
    P0 = guess_P0 if P0 is None else np.asarray(P0, float)
    n = guess_x0.shape[0]
    if x0.shape != (n,) or P0.shape != (n, n):
        raise ValueError(f"x0 must have shape ({n},) and P0 ({n}, {n}) for the {filter_kind!r} "
                         f"filter, got {x0.shape} and {P0.shape}.")  # fmt: skip
    if not np.all(np.isfinite(x0)) or not np.all(np.isfinite(P0)):
        raise ValueError("x0 and P0 must be finite.")
    if not np.allclose(P0, P0.T) or np.any(np.linalg.eigvalsh(0.5 * (P0 + P0.T)) <= 0):
        raise ValueError("P0 must be symmetric positive definite.")
    return x0, P0


def estimate(
    data,
    *,
    filter: str = "nd",
    model=None,
    options: FilterOptions | None = None,
    x0=None,
    P0=None,
    chunk_size: int | None = None,
    check_units: bool = True,
    **start,
) -> LogEstimate:
    """Run an estimator on a log held in memory.

    Args:
        data: {column: (T,) array} or a pandas DataFrame with the columns of
            `required_columns(filter)` (extra columns ignored; NaN = missing).
        filter: "nd" (default), "ls" or "kinematic".
        model: the design model (default `default_nd_model()` / `LinearStochasticModel()`).
        options: filter options (default `DEFAULT_ND_OPTIONS` for ND, `FilterOptions()`).
        x0, P0: the prior; default `log_initial_state` from the first row.
        chunk_size: run in chunks of this many rows carrying (x, P) (None: one run).
        check_units: reject values that look like degrees, rpm or deg/s.
        **start: keywords of `log_initial_state` (vx0, vy0, r0, lam0, var_vx, ...).

    Returns:
        A `LogEstimate`.

    Raises:
        ValueError: naming the column or row of a bad log (see the module docstring).

    Example:
        >>> est = estimate({"t": t, "delta": delta, "omega_f": wf, "omega_r": wr,
        ...                 "r": r, "ax": ax, "ay": ay})  # doctest: +SKIP
        >>> est.column("vx")  # doctest: +SKIP
    """
    _check_kind(filter)
    model = _model_for(filter, model)
    needed = required_columns(filter)
    cols = _as_columns(data, needed)
    _too_few(len(cols["t"]), "the log")
    Rw = 0.33 if model is None else float(model.vehicle.Rw)
    validator = _Validator(filter, Rw=Rw, check_units=check_units, where=lambda i: f"row {i}")
    cols = validator.block(cols)
    first = {c: cols[c][0] for c in needed}
    x0, P0 = _start(filter, first, model, x0, P0, start)
    runner = _Runner(filter, model, options, x0, P0, chunk_size)
    T = len(cols["t"])
    step = T if chunk_size is None else chunk_size
    parts = [runner.block({c: v[i : i + step] for c, v in cols.items()}) for i in range(0, T, step)]
    return LogEstimate(output_columns(filter), np.concatenate(parts), filter, x0, P0,
                       runner.diverged_row)  # fmt: skip


def _format(v: float) -> str:
    return "" if math.isnan(v) else repr(float(v))


def estimate_csv(
    path: str,
    out: str,
    *,
    filter: str = "nd",
    model=None,
    options: FilterOptions | None = None,
    x0=None,
    P0=None,
    chunk_size: int = DEFAULT_CHUNK,
    check_units: bool = True,
    keep_every: int | None = None,
    **start,
) -> dict:
    """Stream a CSV log through an estimator and write the estimates as CSV.

    The file is validated completely first (a bad file fails before any work); then it is
    read, filtered and written `chunk_size` rows at a time, so memory does not grow with the
    log. Output columns: `output_columns(filter)`, full float64 precision, empty = NaN.

    Args:
        path: the log CSV. out: the estimates CSV to write.
        keep_every: also return every k-th output row (for a plot); default: about 20000 rows.
        Others: as `estimate`.

    Returns:
        {"rows", "columns", "diverged_row", "x0", "P0", "kept": (K, k) array}.
    """
    _check_kind(filter)
    model = _model_for(filter, model)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}.")
    needed = required_columns(filter)
    Rw = 0.33 if model is None else float(model.vehicle.Rw)

    def where(i):
        return f"line {i + 2}"

    validator = _Validator(filter, Rw=Rw, check_units=check_units, where=where)
    first = None
    for block in _csv_blocks(path, needed, chunk_size):
        block = validator.block(block)
        if first is None:
            first = {c: block[c][0] for c in needed}
    rows = validator.rows
    _too_few(rows, f"log file {path!r}")
    x0, P0 = _start(filter, first, model, x0, P0, start)
    keep_every = max(1, rows // 20_000) if keep_every is None else int(keep_every)
    validator = _Validator(filter, Rw=Rw, check_units=False, where=where)
    runner = _Runner(filter, model, options, x0, P0, chunk_size if rows > chunk_size else None)
    columns = output_columns(filter)
    kept = []
    with open(out, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for block in _csv_blocks(path, needed, chunk_size):
            start_row = runner.rows
            table = runner.block(validator.block(block))
            writer.writerows([_format(v) for v in row] for row in table)
            offset = (-start_row) % keep_every
            kept.append(table[offset::keep_every])
    return {"rows": rows, "columns": columns, "diverged_row": runner.diverged_row, "x0": x0,
            "P0": P0, "kept": np.concatenate(kept)}  # fmt: skip


def plot_estimate(columns, table, path: str, title: str = "estimates from the log") -> str:
    """PNG of the estimates with +-2 sigma bands (vx, vy, r, the forces, lambda if present)."""
    from ..plots.figures import plt

    names = [n for n in (*ESTIMATE_NAMES, "lam") if n in columns]
    t = table[:, columns.index("t")]
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 1.8 * len(names)), sharex=True)
    units = {"vx": "m/s", "vy": "m/s", "r": "rad/s", "lam": "-"}
    for ax, name in zip(np.atleast_1d(axes), names, strict=True):
        y = table[:, columns.index(name)]
        s = table[:, columns.index(f"{name}_std")]
        ax.plot(t, y, color="tab:blue", lw=1)
        ax.fill_between(t, y - 2 * s, y + 2 * s, color="tab:blue", alpha=0.2, lw=0)
        ax.set_ylabel(f"{name} [{units.get(name, 'N')}]")
        ax.grid(alpha=0.3)
        finite = y[np.isfinite(y)]
        if finite.size:
            lo, hi = float(finite.min()), float(finite.max())
            pad = 0.3 * (hi - lo) + 1e-3 * max(abs(lo), abs(hi), 1.0)
            ax.set_ylim(lo - pad, hi + pad)
    np.atleast_1d(axes)[0].set_title(title + " (+-2 sigma)")
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def default_output_path(log_path: str) -> str:
    """`<log>_estimate.csv` next to the log."""
    root, _ = os.path.splitext(log_path)
    return root + "_estimate.csv"


__all__ = [
    "LogEstimate",
    "estimate",
    "estimate_csv",
    "log_initial_state",
    "output_columns",
    "plot_estimate",
    "required_columns",
]
