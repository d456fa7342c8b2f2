"""`vke estimate` on log files of any format: the options of issue 17 and their runs.

The options: --channels MAP.toml, --dbc FILE.dbc (repeatable), --rate HZ, --list-channels
FILE, --vehicle CAR.toml. A CSV log to a CSV output without --channels, --dbc and --rate
streams as before (`workflows.logs.estimate_csv`); anything else reads the file through
`workflows.log_files`.
"""

import argparse
import os
import time

from ..io.readers import open_log
from ..io.vehicle_file import VehicleFile, load_vehicle
from ..io.writers import check_output_suffix


def add_vehicle_argument(p) -> None:
    """`--vehicle CAR.toml` (VehicleParams fields and a [tire] table)."""
    p.add_argument("--vehicle", metavar="CAR.toml",
                   help="your car: a TOML file of VehicleParams fields (SI) and a [tire] table "
                        "of BurckhardtParams (c1, c2, c3); default the thesis' car")  # fmt: skip


def add_arguments(p) -> None:
    """The log-file options of `vke estimate`."""
    p.add_argument("--channels", metavar="MAP.toml",
                   help="channel map TOML: [signals.NAME] channel, unit, factor")  # fmt: skip
    p.add_argument("--dbc", action="append", default=[], metavar="FILE.dbc",
                   help="DBC file decoding a raw CAN log (.asc, .blf, .log, .trc, .mf4); "
                        "repeat for several")  # fmt: skip
    p.add_argument(
        "--rate",
        type=float,
        metavar="HZ",
        help="grid rate of the aligned signals (default: the fastest signal's)",
    )
    p.add_argument(
        "--list-channels",
        metavar="FILE",
        help="print the channels of FILE (name, unit, rate, samples) and exit",
    )
    add_vehicle_argument(p)


def load_vehicle_arg(args) -> VehicleFile | None:
    """The `--vehicle` file, read and checked (None without one)."""
    return None if getattr(args, "vehicle", None) is None else load_vehicle(args.vehicle)


def vehicle_options(args, estimators=(), *, tire_of=None):
    """`--vehicle` applied: (plant VehicleParams or None, tire, estimators, record or None).

    The file's car is the plant's and every design model's (the filter believes the car it
    runs on); its [tire] table is the tire unless `--tire` gave one (both is an error).

    Args:
        args: the parsed arguments. estimators: names or objects (returned as objects with
            the file's car). tire_of: vehicle -> the `--tire` law or None (e.g.
            `lambda v: load_tire(args, v)`, which checks the tyre at that car's loads).
    """
    vf = load_vehicle_arg(args)
    tire = None if tire_of is None else tire_of(None if vf is None else vf.vehicle)
    if vf is None:
        return None, tire, estimators, None
    if tire is not None and vf.has_tire:
        raise ValueError(f"give the tire once: --tire or the [tire] table of {vf.path!r}.")
    from ..estimators import get_estimators
    from ..workflows.log_files import with_vehicle

    record = vf.record()
    if tire is None:
        tire = vf.tire if vf.has_tire else None
    else:
        record["tire"] = {"tir_file": getattr(args, "tire", None)}
    ests = tuple(with_vehicle(e, vf.vehicle, vf.tire if vf.has_tire else None)
                 for e in get_estimators(estimators)) if estimators else estimators  # fmt: skip
    return vf.vehicle, tire, ests, record


def list_channels(path: str, dbc) -> int:
    """Print the channels of a log file: name, stored unit, rate [Hz], samples."""
    log = open_log(path, dbc=dbc)
    info = log.info()
    width = max([len(i.name) for i in info] + [7])
    print(f"{log.where}: {len(info)} channels")
    print(f"{'channel':<{width}}  {'unit':<10} {'rate_Hz':>10} {'samples':>9}")
    for i in info:
        print(f"{i.name:<{width}}  {i.unit or '-':<10} {i.rate:>10.6g} {i.samples:>9}")
    return 0


def uses_file_path(args) -> bool:
    """True when the log goes through `workflows.log_files` (not the streamed CSV)."""
    csv_in = os.path.splitext(args.log)[1].lower() == ".csv"
    csv_out = args.out is None or os.path.splitext(args.out)[1].lower() == ".csv"
    return bool(args.channels or args.dbc or args.rate is not None or not csv_in or not csv_out)


def estimator_with_vehicle(kind: str, model, vehicle: VehicleFile):
    """The estimator `kind` (with `model` if given) on the car of a vehicle file."""
    from ..workflows.log_files import with_vehicle
    from ..workflows.logs import _estimator

    est = _estimator(kind, model=model)
    return with_vehicle(est, vehicle.vehicle, vehicle.tire if vehicle.has_tire else None)


def write_record(out: str, log: str, est, vehicle: VehicleFile | None, info) -> str:
    """Write the JSON record (`<out>.json`) of a streamed CSV estimate; returns its path."""
    from ..io.tables import write_json
    from ..workflows.log_files import record_path, run_record

    path = record_path(out)
    write_json(path, run_record(est, {"log": log, "format": "CSV"}, vehicle, info))
    print(f"wrote {path} (the parameters used)")
    return path


def run_file(args: argparse.Namespace, kind: str, model, vehicle, out: str) -> int:
    """`vke estimate` through `workflows.log_files.estimate_log`; returns the exit code."""
    from ..workflows.log_files import estimate_log, record_path

    check_output_suffix(out)
    if args.rate is not None and not args.rate > 0:
        raise ValueError(f"--rate must be a positive number of Hz, got {args.rate}.")
    print(f"vke estimate: {kind} filter on {args.log}"
          + (f" with {args.channels}" if args.channels else ""))  # fmt: skip
    start = time.perf_counter()
    result, mapped = estimate_log(
        args.log, out, estimator=kind, model=model, channels=args.channels, dbc=args.dbc,
        rate=args.rate, vehicle=vehicle, check_units=not args.no_unit_check,
        chunk_size=args.chunk, smooth=args.smooth, keep_filtered=args.keep_filtered,
    )  # fmt: skip
    wall = time.perf_counter() - start
    rows = result.table.shape[0]
    if mapped.rate is not None:
        print(f"aligned {len(mapped.signals)} signals on a {mapped.rate:g} Hz grid "
              f"({rows} rows)")  # fmt: skip
    for gap in mapped.gaps:
        print(f"vke estimate: warning: {mapped.sources[gap.signal]} has no samples "
              f"from t = {gap.start:.6g} s to {gap.end:.6g} s")  # fmt: skip
    print(f"wrote {rows} rows x {len(result.columns)} columns to {out} and "
          f"{record_path(out)} ({rows / wall:.0f} rows/s)")  # fmt: skip
    if args.plot:
        from ..plots import save_figures
        from ..plots.logs import plot_estimate
        from ..plots.signals import plot_signals

        root, name = os.path.splitext(out)[0], os.path.basename(args.log)
        figs = {
            os.path.basename(root + ".png"): plot_estimate(
                result.columns, result.table, title=f"{kind} estimates, {name}"
            ),
            os.path.basename(root + "_signals.png"): plot_signals(
                mapped.signals, title=f"signals as read (SI), {name}"
            ),
        }
        paths = save_figures(figs, os.path.dirname(os.path.abspath(out)), dpi=100)
        print(f"wrote {', '.join(paths)}")
    from .estimate import report_warnings  # the divergence and model-fit warnings

    return report_warnings(result, where=lambda row: f"grid row {row}")


__all__ = [
    "add_arguments", "add_vehicle_argument", "estimator_with_vehicle", "list_channels",
    "load_vehicle_arg", "run_file", "uses_file_path", "vehicle_options", "write_record",
]  # fmt: skip
