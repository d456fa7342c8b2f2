"""`vke estimate`: run an estimator on a recorded sensor log (CSV) and write the estimates."""

import argparse
import os
import time

from ..estimators import estimator_names
from ..io import ensure_writable_file, load_filter_params
from ..workflows.logs import DEFAULT_CHUNK, default_output_path, estimate_csv, required_columns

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
            "(nd). The log is streamed in chunks, so its length is not limited by memory."
        ),
    )
    p.add_argument("--log", required=True, help="input log CSV")
    p.add_argument("--filter", default=None, metavar="NAME",
                   help=f"estimator: one of {', '.join(estimator_names())} (default: the "
                        "--params file's, else nd)")  # fmt: skip
    p.add_argument("--params", help="params.json from `vke tune` (the design model)")
    p.add_argument("--out", help="output CSV (default: <log>_estimate.csv)")
    p.add_argument("--plot", action="store_true", help="also write <out>.png with 2-sigma bands")
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK,
                   help=f"rows per chunk ({DEFAULT_CHUNK})")  # fmt: skip
    p.add_argument(
        "--no-unit-check",
        action="store_true",
        help="accept |delta| > 1 rad, wheel speeds above 150 m/s, |r| > 5 rad/s",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run `vke estimate`."""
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
    if args.chunk < 100:
        raise ValueError(f"--chunk must be >= 100 rows, got {args.chunk}.")
    out = args.out or default_output_path(args.log)
    if os.path.abspath(out) == os.path.abspath(args.log):
        raise ValueError("--out must differ from --log (it would overwrite the log).")
    ensure_writable_file(out)
    print(f"vke estimate: {kind} filter on {args.log} (needs {', '.join(required_columns(kind))})")
    start = time.perf_counter()
    info = estimate_csv(args.log, out, estimator=kind, model=model, chunk_size=args.chunk,
                        check_units=not args.no_unit_check)  # fmt: skip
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
    if info.diverged_row is not None:
        print(f"vke estimate: warning: the filter diverged at data row {info.diverged_row} "
              f"(line {info.diverged_row + 2}); estimates from there on are empty.")  # fmt: skip
        return 1
    return 0
