"""Estimation on log files of any format: MDF, CAN with DBC files, CSV, Parquet.

`read_log` reads the signals an estimator needs through a channel map
(`vke_jax.io.channel_map`: channels, units by pint, factors, means), checks them, and puts
them on one grid (`vke_jax.io.align`: measurements at their own samples, inputs
interpolated). `estimate_log` runs the estimator on the result with the in-memory machinery
of `vke_jax.workflows.logs.estimate` and writes the table in the format the output suffix
names, with a JSON record (`<out>.json`) of what was used: file, map, rate, gaps, vehicle.

A table (CSV, Parquet) keeps its own rows unless `rate` is given: its signals already share
one time base, and an empty input cell holds the last value as `workflows.logs` documents. A
table without a map is read as today (SI columns named t, delta, omega_f, ...).
"""

import dataclasses
import os
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import numpy as np

from ..estimators.smoothed import SmoothedEstimator
from ..io.align import GAP_FACTOR, Gap, align, check_time_base
from ..io.channel_map import (
    SIGNAL_UNITS,
    ChannelMap,
    SignalMap,
    check_needed,
    load_channel_map,
    read_signals,
)
from ..io.files import staged_dir
from ..io.readers import open_log
from ..io.tables import write_json
from ..io.vehicle_file import VehicleFile
from ..io.writers import write_table
from ..vehicle.params import BurckhardtParams, VehicleParams
from .logs import (
    MAX_DELTA,
    MAX_WHEEL_SPEED,
    MAX_YAW_RATE,
    LogEstimate,
    _estimator,
    _wheel_radius,
    estimate,
    required_columns,
)


class MappedLog(NamedTuple):
    """A log file's signals, in SI units, ready for `workflows.logs.estimate`.

    Attributes:
        columns: {"t": (T,) [s], signal: (T,)} on one time base (NaN: no measurement).
        signals: {signal: (t (n,), values (n,))} as read, each on its own time base.
        sources: {signal: how messages name it (channel and file)}.
        rate: the grid rate [Hz], or None when a table kept its own rows.
        gaps: the gaps found (`vke_jax.io.align.Gap`).
        dropped: {measurement: samples that shared a grid time with a nearer one}.
        record: what was read, as plain data (file, format, map, DBC files, rate, gaps).
    """

    columns: dict[str, np.ndarray]
    signals: dict[str, tuple[np.ndarray, np.ndarray]]
    sources: dict[str, str]
    rate: float | None
    gaps: tuple[Gap, ...]
    dropped: dict[str, int]
    record: dict


def with_vehicle(est, vehicle: VehicleParams | None = None, tire: BurckhardtParams | None = None):
    """The estimator with its design model's (or its own) vehicle and tire replaced.

    Args:
        est: an estimator object. vehicle, tire: the parameters (None: keep).

    Returns:
        The estimator (same name) with `model.vehicle` / `model.tire` (the kinematic:
        `vehicle`) swapped; a model without that field keeps its own.
    """
    if vehicle is not None:
        if est.model is not None and hasattr(est.model, "vehicle"):
            est = est.replace(model=eqx.tree_at(lambda m: m.vehicle, est.model, vehicle))
        elif est.model is None and hasattr(est, "vehicle"):
            est = est.replace(vehicle=vehicle)
    if (
        tire is not None
        and est.model is not None
        and isinstance(getattr(est.model, "tire", None), BurckhardtParams)
    ):
        est = est.replace(model=eqx.tree_at(lambda m: m.tire, est.model, tire))
    return est


def _check_si(signal: str, t: np.ndarray, v: np.ndarray, source: str, Rw: float) -> None:
    """Values that still look like another unit after conversion (the CSV checks of today)."""
    hint = " (check unit and factor in the map; --no-unit-check if the values are right)"
    limits = {"delta": (MAX_DELTA, "rad at the road wheel: degrees, or a steering-wheel "
                                   "angle without factor = 1 / steering ratio?"),
              "r": (MAX_YAW_RATE, "rad/s: deg/s?")}  # fmt: skip
    for w in ("omega_f", "omega_r"):
        limits[w] = (MAX_WHEEL_SPEED / Rw, f"rad/s ({MAX_WHEEL_SPEED:.0f} m/s at Rw = {Rw} m): "
                     "rpm, or a speed in the wrong unit?")  # fmt: skip
    if signal not in limits:
        return
    limit, what = limits[signal]
    big = np.flatnonzero(np.abs(np.nan_to_num(v)) > limit)
    if big.size:
        i = int(big[0])
        raise ValueError(
            f"{source}: after conversion to SI, {signal} = {float(v[i]):.6g} at t = "
            f"{float(t[i]):.6g} s is beyond +-{limit:.6g} {what}{hint}."
        )


def _identity_map(needed: Sequence[str]) -> ChannelMap:
    return ChannelMap({s: SignalMap(s, (s,), SIGNAL_UNITS[s], 1.0) for s in needed if s != "t"},
                      "the log's own columns")  # fmt: skip


def read_log(
    path: str,
    *,
    estimator="nd",
    channels: str | ChannelMap | None = None,
    dbc: Sequence[str] = (),
    rate: float | None = None,
    Rw: float | None = None,
    check_units: bool = True,
    gap_factor: float = GAP_FACTOR,
) -> MappedLog:
    """The signals an estimator needs from a log file, in SI units on one time base.

    Args:
        path: the log (MDF, CAN log, CSV, Parquet; `vke_jax.io.readers.open_log`).
        estimator: its name or object (which signals are needed; its vehicle's Rw).
        channels: a channel map (TOML path or `ChannelMap`); needed for MDF and CAN.
        dbc: DBC files for a raw CAN log. rate: the grid rate [Hz] (default the fastest
            signal's; a table keeps its rows unless given). Rw: wheel radius [m] for wheel
            speeds given as speeds (default the estimator's vehicle's).
        check_units: reject values that look like degrees, rpm or deg/s after conversion.
        gap_factor: sample intervals over this many median intervals are reported gaps.

    Returns:
        A `MappedLog`.

    Raises:
        ValueError: naming the file, channel or signal (see `vke_jax.io.channel_map`).
    """
    est = _estimator(estimator)
    needed = required_columns(est)
    Rw = _wheel_radius(est) if Rw is None else float(Rw)
    cmap = load_channel_map(channels) if isinstance(channels, str | os.PathLike) else channels
    time = "t"
    if cmap is not None and "t" in cmap.signals:
        time = cmap.signals["t"].channels[0]
    log = open_log(path, dbc=dbc, time=time)
    if cmap is None:
        if log.timed:
            raise ValueError(
                f"{log.where} names its channels its own way: give --channels MAP.toml "
                "(`vke estimate --list-channels FILE` lists them)."
            )
        cmap = _identity_map(needed)
    else:
        check_needed(cmap, needed, timed=log.timed, who=f"the {est.name!r} estimator")
    mapped = read_signals(log, cmap, needed, Rw=Rw)
    sources = {s: m.source for s, m in mapped.items()}
    signals = {s: (m.t, m.values) for s, m in mapped.items()}
    for s, (t, v) in signals.items():
        check_time_base(t, sources[s])
        if check_units:
            _check_si(s, t, v, sources[s], Rw)
    if log.timed or rate is not None:
        aligned = align(signals, est.input_names, rate=rate, gap_factor=gap_factor,
                        sources=sources)  # fmt: skip
        columns, used_rate = aligned.columns, aligned.rate
        gaps, dropped = aligned.gaps, aligned.dropped
    else:
        t = next(iter(signals.values()))[0]
        columns = {"t": t, **{s: v for s, (_, v) in signals.items()}}
        used_rate, dropped = None, {}
        gaps = align(signals, est.input_names, gap_factor=gap_factor, sources=sources).gaps
    record = {
        "log": str(path),
        "format": log.kind,
        "channel_map": cmap.source,
        "signals": cmap.to_dict(),
        "dbc": list(dbc),
        "rate_hz": used_rate,
        "rows": int(columns["t"].shape[0]),
        "gaps": [g._asdict() for g in gaps],
        "dropped_samples": dropped,
    }
    return MappedLog(columns, signals, sources, used_rate, gaps, dropped, record)


def _start_overrides(est, columns) -> dict:
    """vx0 / r0 from the first present samples when the first grid row has none.

    A measurement sampled more slowly than the grid may be missing at the first row, which
    `log_prior` reads; the first present value is the best start there is.
    """

    def first(c):
        v = columns.get(c)
        if v is None or np.isfinite(v[0]):
            return None
        ok = np.flatnonzero(np.isfinite(v))
        return float(v[ok[0]]) if ok.size else None

    start = {}
    if first("r") is not None:
        start["r0"] = first("r")
    wf, wr = first("omega_f"), first("omega_r")
    if (wf is not None or wr is not None) and est.model is not None:
        wf = columns["omega_f"][0] if wf is None else wf
        wr = columns["omega_r"][0] if wr is None else wr
        start["vx0"] = _wheel_radius(est) * (float(wf) + float(wr)) / 2.0
    return start


def record_path(out: str) -> str:
    """The JSON record next to an output table: `<out without suffix>.json`."""
    return os.path.splitext(out)[0] + ".json"


def estimate_log(
    path: str,
    out: str,
    *,
    estimator="nd",
    model=None,
    channels: str | ChannelMap | None = None,
    dbc: Sequence[str] = (),
    rate: float | None = None,
    vehicle: VehicleFile | None = None,
    check_units: bool = True,
    chunk_size: int | None = None,
    smooth: bool = False,
    keep_filtered: bool = False,
) -> tuple[LogEstimate, MappedLog]:
    """Read a log file (`read_log`), run an estimator on it, write the estimates.

    Writes `out` (`.csv`, `.parquet` or `.mf4`: `vke_jax.io.writers.write_table`, columns
    `workflows.logs.output_columns`) and `record_path(out)`, a JSON record of the file, map,
    rate, gaps, estimator and vehicle used. Nothing is written when reading or checking fails,
    and the two files appear together or not at all.

    Args:
        path, channels, dbc, rate, check_units: as `read_log`. out: the table to write.
        estimator: name or object. model: a design model instead of the estimator's.
        vehicle: a `VehicleFile` (`vke_jax.io.vehicle_file.load_vehicle`) for the design
            model and the wheel radius (None: the estimator's own).
        chunk_size, smooth, keep_filtered: as `workflows.logs.estimate` (the RTS smoother
            over the aligned grid; `<name>_filt` columns with `keep_filtered`).

    Returns:
        (the `LogEstimate`, the `MappedLog`).
    """
    est = _estimator(estimator, model=model)
    if vehicle is not None:
        est = with_vehicle(est, vehicle.vehicle, vehicle.tire if vehicle.has_tire else None)
    mapped = read_log(path, estimator=est, channels=channels, dbc=dbc, rate=rate,
                      check_units=check_units)  # fmt: skip
    result = estimate(mapped.columns, estimator=est, check_units=check_units,
                      chunk_size=chunk_size, smooth=smooth, keep_filtered=keep_filtered,
                      **_start_overrides(est, mapped.columns))  # fmt: skip
    record = run_record(est, mapped.record, vehicle, result)
    record["smoothed"] = bool(smooth or isinstance(est, SmoothedEstimator))
    # Both files or neither: staged next to `out`, then moved in.
    with staged_dir(os.path.dirname(os.path.abspath(out))) as stage:
        write_table(os.path.join(stage, os.path.basename(out)), result.columns, result.table)
        write_json(os.path.join(stage, os.path.basename(record_path(out))), record)
    return result, mapped


def _fields(obj) -> dict | None:
    if obj is None:
        return None
    return {f.name: (v if isinstance(v := getattr(obj, f.name), str) else float(v))
            for f in dataclasses.fields(obj)}  # fmt: skip


def run_record(est, read: dict | None, vehicle: VehicleFile | None, result=None) -> dict:
    """The JSON record of an estimate: what was read, the estimator, the parameters used.

    Args:
        est: the estimator run. read: `MappedLog.record` (None for a streamed CSV).
        vehicle: the vehicle file given (None: the estimator's own parameters).
        result: the `LogEstimate` or `LogRun` (for its diverged row).

    Returns:
        {"estimator", what was read, "vehicle_file", "vehicle": VehicleParams fields,
        "tire": BurckhardtParams fields or None (a model without a tire), "diverged_row"}.
    """
    model = est.model
    used = getattr(model, "vehicle", None) if model is not None else getattr(est, "vehicle", None)
    tire = getattr(model, "tire", None)
    record = {"estimator": est.name, **(read or {}),
              "vehicle_file": None if vehicle is None else vehicle.path,
              "vehicle": _fields(VehicleParams() if used is None else used),
              "tire": _fields(tire) if isinstance(tire, BurckhardtParams) else None}  # fmt: skip
    if result is not None:
        record["diverged_row"] = result.diverged_row
    return record


__all__ = ["MappedLog", "estimate_log", "read_log", "record_path", "run_record", "with_vehicle"]
