"""`vke tune`: tune filter parameters by gradient through the simulated-and-filtered runs."""

import argparse
import os

import numpy as np

from .._constants import ESTIMATE_NAMES, WINDOW
from ..estimators import estimator_names, get_estimator
from ..io import ensure_writable_dir, save_filter_params, staged_dir, write_json
from ..vehicle.magic_formula import coefficient_names
from ..vehicle.maneuvers import MANEUVERS
from ..workflows.tuning import INIT_KEYS, LOSS_KINDS, TUNE_TARGETS, run_tuning
from ..workflows.tuning.presets import DEFAULT_TIRE_KEYS, is_entry_key
from ._args import parse_names
from ._log_files import add_vehicle_argument, vehicle_options
from ._tire import load_tire

NAME = "tune"


def add_parser(subparsers) -> None:
    """Register `vke tune`."""
    p = subparsers.add_parser(
        NAME,
        help="tune noise covariances, Burckhardt coefficients or lambda noise by gradient",
        description="Simulate the thesis manoeuvre (or --maneuvers), draw training and "
        "held-out noise seeds, and tune the chosen leaves of a filter's design model (LS, "
        "ND, ...) with Adam through the whole filter. Writes params.json, report.json and "
        "tuning.png.",
    )
    p.add_argument("--filter", required=True,
                   help="the registered filter estimator to tune (one with a design model: "
                   f"from {', '.join(estimator_names())})")  # fmt: skip
    p.add_argument("--tune", required=True, type=_targets,
                   help=f"comma-separated targets from {', '.join(TUNE_TARGETS)} (tire: the "
                   "--tire file's --tire-coefficients, written as tire.tir)")  # fmt: skip
    p.add_argument(
        "--loss",
        choices=LOSS_KINDS,
        default="rmse",
        help="rmse (against the truth), nll (of the innovations), nees (the "
        "reported quantities' mean (error / std)^2 against 1), anees (log of the "
        "ANEES over the states with a truth against their number) or consistency (anees "
        "and the same of the ANIS, each in units of its target's tolerance); default rmse",
    )
    p.add_argument("--maneuvers", type=_maneuvers, default=("thesis",),
                   help="comma-separated manoeuvres to tune on at once, each with the same "
                   f"seeds, the loss the mean of theirs (from {', '.join(MANEUVERS)}; "
                   "default thesis)")  # fmt: skip
    p.add_argument("--init", type=_init, default={},
                   help="starting values, e.g. c1=0.8,c2=20,c3=0.3 or q_lambda=1e-4; with "
                   "--tire, .tir coefficients start the filter's tyre (e.g. PKY1=-12.3) while "
                   "the plant keeps the file's: a recovery run; q_<state> or r_<measurement> "
                   "sets one diagonal entry of Q or R, e.g. q_vx=3e-7")  # fmt: skip
    p.add_argument("--hold", type=parse_names, default=(), metavar="KEYS",
                   help="diagonal entries of Q or R held at their start (the default or "
                   "--init) while --tune q or r tunes the rest, e.g. q_tau_f,q_tau_r (keys "
                   "q_<state>, r_<measurement>)")  # fmt: skip
    p.add_argument("--scales", type=_scales, default={},
                   help="rmse loss: the error per quantity that counts as one unit, in its SI "
                   "unit, e.g. vx=0.02,vy=0.02 (defaults: 0.1 m/s, 0.01 rad/s, 100 N); a "
                   "smaller scale weighs that quantity more")  # fmt: skip
    p.add_argument("--nll-dof", type=_dof, default=None,
                   help="nll loss: degrees of freedom of a Student-t innovation likelihood, "
                   "or 'gaussian' (default: 5 for a filter whose wheel speeds are inputs, "
                   "nd_inputs and nd_static; gaussian for the others)")  # fmt: skip
    p.add_argument("--smooth-wheel-speeds", type=_seconds, default=None, metavar="SECONDS",
                   help="nll loss of a filter whose wheel speeds are inputs (nd_inputs, "
                   "nd_static): run it on "
                   "wheel speeds averaged over this window, against the input-noise bias "
                   "(default 0.036 s; 0: raw)")  # fmt: skip
    p.add_argument("--gradient", choices=("reverse", "forward"), default="reverse",
                   help="differentiation mode (reverse; forward takes a pass per tuned "
                   "scalar: for a few, e.g. burckhardt or lambda-noise, it compiles ~3x faster "
                   "at about the same cost per step)")  # fmt: skip
    p.add_argument("--train-seeds", type=int, default=4)
    p.add_argument("--test-seeds", type=int, default=4)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--lr", type=float, default=0.1, help="Adam learning rate (0.1)")
    p.add_argument("--e", type=float, default=0.5, help="initial offset of the filters (0.5)")
    p.add_argument("--rate", type=float, default=1000.0, help="sensor rate [Hz] (1000)")
    p.add_argument("--duration", type=float, default=3.0, help="run length [s] (3)")
    p.add_argument("--tire", metavar="FILE.tir",
                   help="a Magic Formula 6.1/6.2 tyre (.tir) for the simulated plant and the "
                   "filter's design model; with --tune tire its coefficients are tuned and "
                   "written as tire.tir (instead of params.json)")  # fmt: skip
    add_vehicle_argument(p)
    p.add_argument("--tire-coefficients", type=parse_names, default=DEFAULT_TIRE_KEYS,
                   metavar="KEYS", help="--tune tire: the .tir coefficients to fit, the rest "
                   f"frozen (default {','.join(DEFAULT_TIRE_KEYS)}: on the thesis manoeuvre "
                   "the NLL recovers the cornering stiffness PKY1 and the longitudinal peak "
                   "PDX1 against the frozen lateral peak PDY1; PKX1 comes out 15-19%% low, and "
                   "PDX1 with PDY1 together trade off with lambda; docs/model.md)")  # fmt: skip
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=run)


def _maneuvers(text: str) -> tuple[str, ...]:
    values = tuple(v.strip() for v in text.split(",") if v.strip())
    bad = [v for v in values if v not in MANEUVERS]
    if bad or not values or len(set(values)) < len(values):
        raise argparse.ArgumentTypeError(
            f"need distinct manoeuvres from {', '.join(MANEUVERS)}, got {text!r}"
        )
    return values


def _targets(text: str) -> tuple[str, ...]:
    values = tuple(v.strip() for v in text.split(",") if v.strip())
    bad = [v for v in values if v not in TUNE_TARGETS]
    if bad or not values:
        raise argparse.ArgumentTypeError(f"unknown target(s) {bad}; choose from {TUNE_TARGETS}")
    return values


def _key_values(text: str, flag: str, allowed) -> dict[str, float]:
    """Parse "k1=v1,k2=v2" into floats, naming the flag and the bad key or value."""
    out = {}
    for item in (v for v in text.split(",") if v.strip()):
        key, _, value = item.partition("=")
        key = key.strip()
        if key not in allowed:
            raise argparse.ArgumentTypeError(
                f"unknown {flag} key {key!r}; use {', '.join(allowed)}"
            )
        try:
            out[key] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{flag} {key} needs a number, got {value!r}"
            ) from None
    return out


def _dof(text: str) -> float:
    # inf, the Gaussian limit, stands for "gaussian"; None is the default.
    if text.strip().lower() == "gaussian":
        return np.inf
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--nll-dof needs a number or 'gaussian', got {text!r}"
        ) from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"--nll-dof must be > 0, got {value:g}")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"needs a time in seconds, got {text!r}") from None
    if not (np.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"needs a time >= 0 s, got {value:g}")
    return value


def _init(text: str) -> dict[str, float]:
    # A .tir coefficient starts the filter's Magic Formula tyre there (`initial_model`).
    # The entry keys (q_<state>, r_<measurement>) are checked against the filter's model
    # later (`initial_model`).
    tir_keys = coefficient_names()
    keys = []
    for item in (v for v in text.split(",") if v.strip()):
        key = item.partition("=")[0].strip()
        if key not in INIT_KEYS and key not in tir_keys and not is_entry_key(key):
            raise argparse.ArgumentTypeError(
                f"unknown --init key {key!r}; use {', '.join(INIT_KEYS)}, q_<state>, "
                "r_<measurement> or, with --tire, a .tir coefficient such as PKX1"
            )
        keys.append(key)
    return _key_values(text, "--init", keys)


def _scales(text: str) -> dict[str, float]:
    out = _key_values(text, "--scales", ESTIMATE_NAMES)
    for key, value in out.items():
        if not (np.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"--scales {key} must be > 0, got {value:g}")
    return out


def _check(args: argparse.Namespace) -> None:
    # Checked here, not as argparse choices: building the estimators' models when the parser
    # is built would start JAX's backend before `vke montecarlo --devices` can set it up.
    if get_estimator(args.filter).model is None:
        raise ValueError(f"--filter {args.filter} has no design model to tune; choose a filter "
                         "estimator such as ls, nd or nd_static.")  # fmt: skip
    if not args.lr > 0:
        raise ValueError(f"--lr must be > 0, got {args.lr}.")
    if args.train_seeds < 1:
        raise ValueError("the training set is empty: --train-seeds must be >= 1.")
    if args.test_seeds < 1:
        raise ValueError("--test-seeds must be >= 1: the report always gives held-out figures.")
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}.")
    if not (np.isfinite(args.rate) and args.rate > 0):
        raise ValueError(f"--rate must be > 0 Hz, got {args.rate}.")
    # The losses and the report average over the thesis window: a run that ends before
    # the window holds no sample of it.
    if not (np.isfinite(args.duration) and args.duration > WINDOW[0] + 2.0 / args.rate):
        raise ValueError(
            f"--duration {args.duration:g} s ends before the tuning window, which starts at "
            f"t = {WINDOW[0]:g} s (the filters' start-up is left out); use --duration > "
            f"{WINDOW[0]:g}, e.g. the default 3."
        )


def run(args: argparse.Namespace) -> int:
    """Run `vke tune`."""
    _check(args)
    # `tire`: the --tire law (read and checked once, at the file's car) or the vehicle
    # file's [tire] table; only the first is the filter's tyre to tune.
    vehicle, vehicle_tire, (estimator,), vehicle_record = vehicle_options(
        args, (args.filter,), tire_of=lambda v: load_tire(args, v)
    )
    tire = vehicle_tire if getattr(args, "tire", None) else None
    if tire is not None and set(args.tune) != {"tire"}:
        # params.json holds Burckhardt's c1, c2, c3: a tuned MF model is saved as tire.tir.
        raise ValueError("with --tire, vke tune tunes the tyre only (--tune tire): params.json "
                         "holds a Burckhardt tire, so Q, R or lambda noise tuned with a Magic "
                         "Formula tyre could not be saved.")  # fmt: skip
    if "tire" in args.tune and tire is None:
        raise ValueError("--tune tire needs the Magic Formula tyre to start from: --tire FILE.tir.")
    out = ensure_writable_dir(args.out)
    outcome = run_tuning(
        estimator, args.tune, loss=args.loss, init=args.init, scales=args.scales,
        nll_dof=args.nll_dof, smoothing_s=args.smooth_wheel_speeds, gradient=args.gradient,
        train_seeds=args.train_seeds, test_seeds=args.test_seeds, steps=args.steps,
        learning_rate=args.lr, e=args.e, rate=args.rate, duration=args.duration,
        progress=not args.no_progress, log=print, tire=tire,
        tire_keys=args.tire_coefficients, vehicle=vehicle,
        plant_tire=None if tire is not None else vehicle_tire, maneuvers=args.maneuvers,
        hold=args.hold,
    )  # fmt: skip
    result, report = outcome.result, outcome.report
    if vehicle_record is not None:  # --vehicle: the car the plant and the filter ran with
        report["vehicle"] = vehicle_record
    # The figure first: a failure drawing it then leaves no params.json without it.
    # matplotlib imported here, not with the CLI: the other commands start 0.5 s sooner.
    from ..plots import save_figures
    from ..plots.tuning import plot_history

    figure = plot_history(result.history, outcome.trainables)
    written = "tire.tir" if tire is not None else "params.json"
    # Staged: a failure while writing leaves an existing --out folder as it was.
    with staged_dir(out) as stage:
        if tire is not None:
            result.params.tire.to_tir(os.path.join(stage, "tire.tir"))
        else:
            save_filter_params(os.path.join(stage, "params.json"), outcome.estimator,
                               result.params)  # fmt: skip
        write_json(os.path.join(stage, "report.json"), report)
        save_figures({"tuning.png": figure}, stage, dpi=100)
    print(f"{result.message}; held-out loss {report['test']['before']:.4g} -> "
          f"{report['test']['after']:.4g}; wrote {out}/{written}, report.json, "
          "tuning.png")  # fmt: skip
    if not result.ok:
        print(f"vke tune: error: {result.message}")
        return 1
    return 0
