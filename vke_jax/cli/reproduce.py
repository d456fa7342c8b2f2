"""`vke reproduce`: the thesis comparison over offsets and seeds, with figures and tables."""

import argparse
import os
import time

import numpy as np

from .._constants import WINDOW
from ..estimators import estimator_names, get_estimator, get_estimators
from ..filters.continuous import FORMS, ContinuousOptions
from ..io import atomic_open, ensure_writable_dir, load_filter_params, staged_dir, write_json
from ..workflows.montecarlo.batch import check_offsets_seeds, check_speeds
from ..workflows.report import summary_dict, summary_markdown
from ..workflows.reproduction import (
    MODES,
    THESIS_ESTIMATORS,
    THESIS_OFFSETS,
    THESIS_VX0,
    reproduce,
    summarize,
)
from ._args import parse_names, parse_offsets
from ._log_files import add_vehicle_argument, vehicle_options
from ._tire import add_tire_arguments, load_tire, tire_label, with_tire

NAME = "reproduce"


def add_parser(subparsers) -> None:
    """Register `vke reproduce`."""
    p = subparsers.add_parser(
        NAME,
        help="reproduce the thesis' LS vs ND comparison over offsets and noise seeds",
        description="Run the thesis manoeuvre, the kinematic, LS and ND estimators (and the "
        "ND filter exactly as the thesis has it, for comparison; any registered estimators with "
        "--estimators) for every offset and seed; "
        "write summary.json, summary.md and the figures.",
    )
    p.add_argument("--seeds", type=int, default=8, help="noise seeds per offset (8)")
    p.add_argument("--estimators", type=parse_names, default=THESIS_ESTIMATORS,
                   help="comma-separated registered estimators (default: the thesis' "
                   f"{','.join(THESIS_ESTIMATORS)}; registered: "
                   f"{','.join(estimator_names())})")  # fmt: skip
    p.add_argument("--offsets", type=parse_offsets, default=THESIS_OFFSETS,
                   help="comma-separated initial offsets e (0.1,0.3,0.5,1)")  # fmt: skip
    p.add_argument("--rate", type=float, default=1000.0, help="sensor rate [Hz] (1000)")
    p.add_argument("--out", default="reproduction", help="output directory (./reproduction)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--params", help="params.json from `vke tune`: replaces that filter's model")
    add_tire_arguments(p)  # the plant's and every tire design model's (ND) tyre
    add_vehicle_argument(p)
    p.add_argument("--mode", choices=MODES, default=MODES[0],
                   help="integration of the LS/ND filters: continuous-discrete (default) or "
                   "continuous (the thesis' Kalman-Bucy ODE; also runs the default for a "
                   "side-by-side table and reports Table 3 step statistics)")  # fmt: skip
    p.add_argument("--rtol", type=float, default=8e-4,
                   help="continuous mode: solver rtol (thesis ode45: 8e-4)")  # fmt: skip
    p.add_argument("--atol", type=float, default=8e-4,
                   help="continuous mode: solver atol (thesis ode45: 8e-4)")  # fmt: skip
    p.add_argument("--form", choices=FORMS, default="information",
                   help="continuous mode: integrate P^-1 (information, default) or P")  # fmt: skip
    p.add_argument("--max-steps", type=int, default=100_000,
                   help="continuous mode: solver step budget per run (100000)")  # fmt: skip
    p.set_defaults(run=run)


def with_params(estimators, path: str, say) -> tuple:
    """The estimators with the one named in a params.json replaced by the file's model
    (appended when it is not among them)."""
    name, model = load_filter_params(path)
    tuned = get_estimator(name).replace(model=model)
    say(f"using the tuned {name.upper()} filter from {path}")
    names = [est.name for est in estimators]
    if name not in names:
        return (*estimators, tuned)
    return tuple(tuned if est.name == name else est for est in estimators)


def run(args: argparse.Namespace) -> int:
    """Run `vke reproduce`."""
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}.")
    if not args.rate > 0:
        raise ValueError(f"--rate must be > 0 Hz, got {args.rate}.")
    if args.mode == "continuous" and not (args.rtol > 0 and args.atol > 0):
        raise ValueError(f"--rtol and --atol must be > 0, got {args.rtol}, {args.atol}.")
    estimators = get_estimators(args.estimators)
    # As `reproduce` checks them, but before --out is made: a wrong offset leaves no folder.
    e, _ = check_offsets_seeds(args.offsets, None)
    check_speeds(np.full(e.shape, THESIS_VX0), e, estimators)
    out = ensure_writable_dir(args.out)
    start = time.perf_counter()

    def say(text):
        print(f"[{time.perf_counter() - start:6.1f} s] {text}", flush=True)

    if args.params:
        estimators = with_params(estimators, args.params, say)
    vehicle, tire, estimators, vehicle_record = vehicle_options(
        args, estimators, tire_of=lambda v: load_tire(args, v)
    )
    if getattr(args, "tire", None) is not None:
        estimators = with_tire(estimators, tire)
        say(f"plant and tire design models: {tire_label(args)}")
    if vehicle_record is not None:
        say(f"plant and design models: the car of {args.vehicle}")
    continuous, solver, discrete = None, None, None
    common = {"estimators": estimators, "seeds": args.seeds, "offsets": args.offsets,
              "rate": args.rate, "progress": say, "tire": tire, "vehicle": vehicle}  # fmt: skip
    if args.mode == "continuous":
        continuous = ContinuousOptions(rtol=args.rtol, atol=args.atol, form=args.form,
                                       max_steps=args.max_steps)  # fmt: skip
        solver = {"solver": "Dopri5", "rtol": args.rtol, "atol": args.atol, "form": args.form,
                  "max_steps": args.max_steps}  # fmt: skip
        discrete = summarize(reproduce(**common), WINDOW)
    rep = reproduce(mode=args.mode, continuous=continuous, **common)
    say("computing error tables")
    summary = summary_dict(rep, rate_hz=args.rate, seeds=args.seeds, discrete_rows=discrete,
                           solver=solver)  # fmt: skip
    if vehicle_record is not None:  # --vehicle: the car the plant and the filters ran with
        summary["vehicle"] = vehicle_record
    for line in (f for row in summary.get("step_statistics", ()) for f in row["failures"]):
        say(f"solve failed: {line}")
    figures = {}
    if not args.no_figures:
        # Imported here: matplotlib costs about 0.5 s of a `--no-figures` run's start.
        from ..plots.reproduction import reproduction_figures

        say("drawing figures")
        figures = reproduction_figures(rep)
    # Everything is computed before the first file is written, into a staged folder that
    # is moved into --out at the end: a failure leaves an existing --out as it was.
    markdown = summary_markdown(summary, estimators, time.perf_counter() - start)
    with staged_dir(out) as stage:
        if figures:
            from ..plots import save_figures

            save_figures(figures, stage)
        with atomic_open(os.path.join(stage, "summary.md")) as handle:
            handle.write(markdown)
        write_json(os.path.join(stage, "summary.json"), summary)
    say(f"wrote {out}/summary.json, {out}/summary.md" + ("" if args.no_figures else " and figures"))
    return 0
