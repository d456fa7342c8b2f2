"""`vke estimate`: run an estimator on a recorded sensor log (CSV) and write the estimates."""

import argparse
import os
import time

from ..estimators import estimator_names, get_estimator
from ..io import ensure_writable_file, load_filter_params
from ..workflows.logs import DEFAULT_CHUNK, default_output_path, estimate_csv, required_columns
from . import _log_files
from ._tire import add_tire_arguments, load_tire, with_tire

NAME = "estimate"


def add_parser(subparsers) -> None:
    """Register `vke estimate`."""
    p = subparsers.add_parser(
        NAME,
        help="estimate vx, vy, r, tire forces (and lambda) from a sensor log CSV",
        description=(
            "Read a log CSV (header row, SI units, any column order, extra columns ignored): "
            "t, delta, omega_f, omega_r, r, ax, ay, and Tb for --filter ls. Empty cells are "
            "missing measurements; an empty input cell (delta, Tb; omega_f, omega_r for nd) "
            "holds the last value. Sample times may be non-uniform. The filter starts from "
            "the first row (vx0 = Rw (omega_f + omega_r)/2, r0 = r, vy0 = 0, lambda0 = 1). "
            "Writes t, vx, vy, r, Fxf, Fyf, Fxr, Fyr, their _std columns, and lam, lam_std "
            "(nd). The log is streamed in chunks, so its length is not limited by memory. "
            "With the logs extra: MDF files, CAN logs (--dbc) and Parquet, read through a "
            "channel map (--channels MAP.toml; --list-channels FILE shows the names)."
        ),
    )
    p.add_argument("--log", help="input log: CSV; with the logs extra also MDF (.mf4, .mdf, "
                                 ".dat), a CAN log with --dbc, Parquet")  # fmt: skip
    p.add_argument("--filter", default=None, metavar="NAME",
                   help=f"estimator: one of {', '.join(estimator_names())} (default: the "
                        "--params file's, else nd)")  # fmt: skip
    p.add_argument("--params", help="params.json from `vke tune` (the design model)")
    add_tire_arguments(p)
    p.add_argument("--out", help="output .csv, .parquet or .mf4 (default: <log>_estimate.csv)")
    p.add_argument("--plot", action="store_true", help="also write <out>.png with 2-sigma bands")
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK,
                   help=f"rows per chunk ({DEFAULT_CHUNK})")  # fmt: skip
    p.add_argument("--smooth", action="store_true",
                   help="write the fixed-interval (RTS) smoothed estimates (the whole log "
                        "informs each row) in the same columns, _std from the smoothed "
                        "covariance")  # fmt: skip
    p.add_argument("--keep-filtered", action="store_true",
                   help="with --smooth, also write the filter's values as <name>_filt")  # fmt: skip
    p.add_argument(
        "--no-unit-check",
        action="store_true",
        help="accept |delta| > 1 rad, wheel speeds above 150 m/s, |r| > 5 rad/s",
    )
    _log_files.add_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run `vke estimate`."""
    if args.list_channels is not None:
        return _log_files.list_channels(args.list_channels, args.dbc)
    if args.log is None:
        raise ValueError("give --log FILE (or --list-channels FILE to see a file's channels).")
    vehicle = _log_files.load_vehicle_arg(args)
    model, kind = None, args.filter
    if args.params is not None:
        params_kind, model = load_filter_params(args.params)
        if kind is None:
            kind = params_kind
        elif kind != params_kind:
            raise ValueError(
                f"--params {args.params!r} holds a {params_kind!r} model, but --filter is "
                f"{kind!r}; drop --filter or pass a {kind!r} params file."
            )
    kind = kind or "nd"
    tire = load_tire(args, None if vehicle is None else vehicle.vehicle)
    if tire is not None:  # the filter's design model gets the tyre (nd; ls has no tire model)
        base = get_estimator(kind)
        base = base if model is None else base.replace(model=model)
        model = with_tire((base,), tire)[0].model
    if args.chunk < 100:
        raise ValueError(f"--chunk must be >= 100 rows, got {args.chunk}.")
    if args.keep_filtered and not args.smooth:
        raise ValueError("--keep-filtered adds the filtered columns beside the smoothed ones; "
                         "give --smooth too.")  # fmt: skip
    out = args.out or default_output_path(args.log)
    if os.path.abspath(out) == os.path.abspath(args.log):
        raise ValueError("--out must differ from --log (it would overwrite the log).")
    ensure_writable_file(out)
    if _log_files.uses_file_path(args):
        return _log_files.run_file(args, kind, model, vehicle, out)
    estimator = kind if vehicle is None else _log_files.estimator_with_vehicle(kind, model, vehicle)
    print(f"vke estimate: {kind} filter on {args.log} (needs {', '.join(required_columns(kind))})")
    start = time.perf_counter()
    info = estimate_csv(args.log, out, estimator=estimator, model=None if vehicle else model,
                        chunk_size=args.chunk, check_units=not args.no_unit_check,
                        smooth=args.smooth, keep_filtered=args.keep_filtered)  # fmt: skip
    if vehicle is not None:
        _log_files.write_record(out, args.log, estimator, vehicle, info)
    wall = time.perf_counter() - start
    print(f"wrote {info.rows} rows x {len(info.columns)} columns to {out} "
          f"({info.rows / wall:.0f} rows/s)")  # fmt: skip
    if args.plot:
        from ..plots import save_figures
        from ..plots.logs import plot_estimate

        png = os.path.splitext(out)[0] + ".png"
        fig = plot_estimate(info.columns, info.kept, title=f"{kind} estimates, {args.log}")
        save_figures({os.path.basename(png): fig}, os.path.dirname(os.path.abspath(png)), dpi=100)
        print(f"wrote {png}")
    return report_warnings(info, where=lambda row: f"data row {row} (line {row + 2})")


def report_warnings(info, *, where=lambda row: f"row {row}") -> int:
    """Print the divergence and model-fit warnings of a `LogRun` / `LogEstimate`; the exit
    code: 1 if the filter diverged or the log does not fit the design model, else 0.

    Args:
        info: the run's result (its diverged_row, diverged_time, diverged_reason, fit).
        where: how a row index is named ("data row 5 (line 7)").
    """
    code = 0
    if info.diverged_row is not None:
        when = "" if info.diverged_time is None else f" at t = {info.diverged_time:.6g} s"
        why = "" if info.diverged_reason is None else f": {info.diverged_reason}"
        print(f"vke estimate: warning: the filter diverged at {where(info.diverged_row)}{when}"
              f"{why}; estimates from there on are empty.")  # fmt: skip
        code = 1
    fit = getattr(info, "fit", None)
    if fit is not None and not fit.ok:
        print(f"vke estimate: warning: {fit.message}")
        code = 1
    return code
