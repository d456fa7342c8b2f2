"""`vke tune`: tune filter parameters by gradient through the simulated-and-filtered runs."""

import argparse
import functools
import os
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._constants import ESTIMATE_NAMES
from ..estimators import default_nd_model, run_ls, run_nd, truth_of
from ..evaluation.metrics import friction_curve_error, rmse, window_mask
from ..filters.models.linear_stochastic import LinearStochasticModel
from ..io import ensure_writable_dir, save_filter_params, write_json
from ..vehicle.maneuvers import ThesisManeuver
from ..vehicle.params import BurckhardtParams, VehicleParams
from ..vehicle.plant import simulate
from ..vehicle.sensors import sample_sensors
from ..workflows.tuning import (
    DEFAULT_SCALES,
    ROBUST_ND_NLL,
    TUNE_TARGETS,
    TuningBatch,
    fit,
    float_leaves_as_arrays,
    make_loss,
    preset_trainables,
    scale_tire_to_unit_c1,
    smoothing_width,
)

NAME = "tune"
INIT_KEYS = ("c1", "c2", "c3", "q_lambda", "q", "r")


def add_parser(subparsers) -> None:
    """Register `vke tune`."""
    p = subparsers.add_parser(
        NAME,
        help="tune noise covariances, Burckhardt coefficients or lambda noise by gradient",
        description="Simulate the thesis manoeuvre, draw training and held-out noise seeds, "
        "and tune the chosen leaves of the LS or ND design model with Adam through the whole "
        "filter. Writes params.json, report.json and tuning.png.",
    )
    p.add_argument("--filter", choices=("ls", "nd"), required=True)
    p.add_argument("--tune", required=True, type=_targets,
                   help=f"comma-separated targets from {', '.join(TUNE_TARGETS)}")  # fmt: skip
    p.add_argument("--loss", choices=("rmse", "nll", "nees"), default="rmse")
    p.add_argument("--init", type=_init, default={},
                   help="starting values, e.g. c1=0.8,c2=20,c3=0.3 or q_lambda=1e-4")  # fmt: skip
    p.add_argument("--scales", type=_scales, default={},
                   help="rmse loss: the error per quantity that counts as one unit, in its SI "
                   "unit, e.g. vx=0.02,vy=0.02 (defaults: 0.1 m/s, 0.01 rad/s, 100 N); a "
                   "smaller scale weighs that quantity more")  # fmt: skip
    p.add_argument("--nll-dof", type=_dof, default=None,
                   help="nll loss: degrees of freedom of a Student-t innovation likelihood, "
                   "or 'gaussian' (default: 5 for the ND filter, gaussian for LS)")  # fmt: skip
    p.add_argument("--smooth-wheel-speeds", type=_seconds, default=None, metavar="SECONDS",
                   help="ND nll loss: run the filter on wheel speeds averaged over this "
                   "window, against the input-noise bias (default 0.036 s; 0: raw)")  # fmt: skip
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
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=run)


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


def nll_settings(filter_kind: str, loss: str, dof, smoothing_s, rate: float) -> dict:
    """The NLL options of `vke tune` after defaults: {"dof", "wheel_speed_smoothing_s",
    "wheel_speed_smoothing"} (the last in samples); Gaussian and raw unless the loss is
    "nll"."""
    if loss != "nll":
        if dof is not None or smoothing_s is not None:
            raise ValueError("--nll-dof and --smooth-wheel-speeds apply to --loss nll only.")
        return {"dof": None, "wheel_speed_smoothing_s": 0.0, "wheel_speed_smoothing": 1}
    if filter_kind == "ls":
        if smoothing_s:
            raise ValueError("--smooth-wheel-speeds is for the ND filter, whose wheel speeds "
                             "are inputs; the LS filter measures them.")  # fmt: skip
        smoothing_s = 0.0
    robust = ROBUST_ND_NLL if filter_kind == "nd" else {"dof": None}
    dof = robust["dof"] if dof is None else (None if np.isinf(dof) else dof)
    if smoothing_s is None:
        smoothing_s = robust["wheel_speed_smoothing_s"]
    width = smoothing_width(smoothing_s, rate)
    return {"dof": dof, "wheel_speed_smoothing_s": smoothing_s, "wheel_speed_smoothing": width}


def _init(text: str) -> dict[str, float]:
    return _key_values(text, "--init", INIT_KEYS)


def _scales(text: str) -> dict[str, float]:
    out = _key_values(text, "--scales", ESTIMATE_NAMES)
    for key, value in out.items():
        if not (np.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"--scales {key} must be > 0, got {value:g}")
    return out


def initial_model(filter_kind: str, targets, init: dict[str, float]):
    """The design model tuning starts from: defaults, then the `--init` values."""

    if filter_kind == "ls":
        model = LinearStochasticModel()
    else:
        model = default_nd_model()
    for key in ("c1", "c2", "c3"):
        if key in init:
            if filter_kind != "nd":
                raise ValueError(f"--init {key} applies to the ND filter only.")
            model = eqx.tree_at(lambda m, k=key: getattr(m.tire, k), model, init[key])
    if "q" in init:
        model = eqx.tree_at(lambda m: m.Q, model, init["q"] * jnp.eye(model.Q.shape[0]))
    if "r" in init:
        model = eqx.tree_at(lambda m: m.R, model, init["r"] * jnp.eye(model.R.shape[0]))
    if "q_lambda" in init:
        if filter_kind != "nd":
            raise ValueError("--init q_lambda applies to the ND filter only.")
        model = eqx.tree_at(lambda m: m.Q, model, model.Q.at[7, 7].set(init["q_lambda"]))
    if filter_kind == "nd" and "q" in targets:
        # A log-parametrised diagonal needs positive starting values.
        Q = model.Q + jnp.diag(jnp.where(jnp.diagonal(model.Q) > 0, 0.0, 1e-8))
        model = eqx.tree_at(lambda m: m.Q, model, Q)
    return model


def _tire_dict(tire) -> dict[str, float]:
    return {k: float(getattr(tire, k)) for k in ("c1", "c2", "c3")}


def _tire_text(tire) -> str:
    return "(" + ", ".join(f"{v:.4g}" for v in _tire_dict(tire).values()) + ")"


def tuning_batches(n_train, n_test, e, rate, duration):
    """The true run and the training / held-out batches (seeds 0.. and 1000..)."""
    traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=rate,
                    duration=duration)  # fmt: skip

    def batch(seeds):
        keys = jax.vmap(jax.random.key)(jnp.asarray(seeds))
        z = jax.vmap(lambda k: sample_sensors(traj, key=k))(keys)
        return TuningBatch(traj, z, jnp.full((len(seeds),), float(e)))

    return traj, batch(list(range(n_train))), batch(list(range(1000, 1000 + n_test)))


def held_out_rmse(filter_kind, model, batch, window=(0.5, 3.0)) -> dict[str, float]:
    """Mean over the batch's seeds of the RMSE per quantity over `window` [s].

    Returns {"vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr"} in m/s, rad/s and N.
    """
    values = np.asarray(held_out_runs(filter_kind, model, batch, window)[0]).mean(axis=0)
    return {q: float(v) for q, v in zip(ESTIMATE_NAMES, values, strict=True)}


def format_rmse_table(rows: dict, names=("vx", "vy", "Fxf", "Fyf", "Fxr", "Fyr")) -> str:
    """A text table of RMSE figures: one row per label, one column per quantity.

    Args:
        rows: {label: {quantity: RMSE}} (as from `held_out_rmse`), in m/s, rad/s or N.
        names: the quantities to show, in order.
    """
    lines = [f"{'held-out RMSE':24}" + "".join(f"{n:>10}" for n in names)]
    for label, values in rows.items():
        lines.append(f"{label:24}" + "".join(f"{values[n]:10.4g}" for n in names))
    return "\n".join(lines)


def held_out_runs(filter_kind, model, batch, window=(0.5, 3.0)):
    """The filter with its default options on every record of `batch`.

    One compiled program per filter kind and batch shape, shared by every model (so the
    before/after comparisons of a tuning run compile once).

    Returns:
        (rmse, lam): (S, 7) RMSE per seed of [vx, vy, r, Fxf, Fyf, Fxr, Fyr] over `window`
        [m/s, rad/s, N] and (S, T) the lambda estimates (NaN for LS).
    """
    model = float_leaves_as_arrays(model)
    return _held_out(filter_kind, tuple(window), model, batch.traj, batch.z, batch.e)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _held_out(filter_kind, window, model, traj, z, e):
    runner = run_ls if filter_kind == "ls" else run_nd
    mask = window_mask(traj.ts, window)

    def one(zz, ee):
        run = runner(traj, zz, ee, model=model)
        return rmse(run.estimate, truth_of(traj), mask), run.lam

    return jax.vmap(one)(z, e)


def plot_history(history, trainables, path) -> str:
    """PNG of the loss curve and of the tuned parameters' paths; returns `path`."""
    from ..plots.figures import plt

    fig, axes = plt.subplots(1 + len(trainables), 1, figsize=(7, 2.4 * (1 + len(trainables))))
    axes = np.atleast_1d(axes)
    axes[0].semilogy(history["loss"] - min(0.0, np.min(history["loss"])) + 1e-12)
    axes[0].set_ylabel("loss")
    for ax, t in zip(axes[1:], trainables, strict=True):
        values = np.asarray(history[t.name])
        values = values.reshape(len(values), -1)
        if t.transform == "diag_exp":
            n = int(np.sqrt(values.shape[1]))
            values = values[:, :: n + 1]
        ax.semilogy(values)
        ax.set_ylabel(t.name)
    axes[-1].set_xlabel("step")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run(args: argparse.Namespace) -> int:
    """Run `vke tune`."""
    if not args.lr > 0:
        raise ValueError(f"--lr must be > 0, got {args.lr}.")
    if args.train_seeds < 1:
        raise ValueError("the training set is empty: --train-seeds must be >= 1.")
    if args.test_seeds < 1:
        raise ValueError("--test-seeds must be >= 1: the report always gives held-out figures.")
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}.")
    out = ensure_writable_dir(args.out)
    trainables = preset_trainables(args.filter, args.tune)
    nll = nll_settings(args.filter, args.loss, args.nll_dof, args.smooth_wheel_speeds, args.rate)
    given = initial_model(args.filter, args.tune, args.init)
    model0 = given
    if "burckhardt" in args.tune:
        # c1 and lambda trade off: fix the scale at c1 = 1 and let lambda carry the level.
        model0 = scale_tire_to_unit_c1(given)
        print(f"start tire (c1, c2, c3) = {_tire_text(given.tire)} scaled to c1 = 1: "
              f"{_tire_text(model0.tire)}")  # fmt: skip
    start = time.perf_counter()
    print(f"simulating; {args.train_seeds} training and {args.test_seeds} held-out seeds")
    _, train, test = tuning_batches(args.train_seeds, args.test_seeds, args.e, args.rate,
                                    args.duration)  # fmt: skip
    loss = make_loss(args.loss, args.filter, scales=args.scales, dof=nll["dof"],
                     wheel_speed_smoothing=nll["wheel_speed_smoothing"])  # fmt: skip
    loss_jit = jax.jit(loss)
    before = {"train": float(loss_jit(model0, train)), "test": float(loss_jit(model0, test))}
    print(f"tuning {', '.join(t.name for t in trainables)} by the {args.loss} loss "
          f"({args.gradient}-mode gradient)")  # fmt: skip
    result = fit(model0, trainables, loss, train, learning_rate=args.lr, steps=args.steps,
                 gradient=args.gradient, progress=not args.no_progress)  # fmt: skip
    save_filter_params(os.path.join(out, "params.json"), args.filter, result.params)
    after = {"train": result.final_loss, "test": float(loss_jit(result.params, test))}
    report = {
        "loss": args.loss,
        "filter": args.filter,
        "tune": list(args.tune),
        "train": {"before": before["train"], "after": after["train"]},
        "test": {"before": before["test"], "after": after["test"]},
        "rmse_test_before": held_out_rmse(args.filter, given, test),
        "rmse_test_after": held_out_rmse(args.filter, result.params, test),
        "steps": result.steps,
        "scales": {**DEFAULT_SCALES, **args.scales} if args.loss == "rmse" else None,
        "nll": nll if args.loss == "nll" else None,
        "gradient": args.gradient,
        "message": result.message,
        "wall_s": time.perf_counter() - start,
        "tuned": {t.name: np.asarray(t.get(result.params)) for t in trainables},
    }
    if args.filter == "nd":
        tire = result.params.tire
        if "burckhardt" in args.tune:
            report["start_tire"] = {"given": _tire_dict(given.tire),
                                    "scaled_to_unit_c1": _tire_dict(model0.tire)}  # fmt: skip
            report["rmse_test_start_unit_c1"] = held_out_rmse(args.filter, model0, test)
            # The bar of issue 5's demonstration 2: the same filter with the plant's tire.
            true_tire = eqx.tree_at(lambda m: m.tire, given, BurckhardtParams())
            report["rmse_test_true_tire"] = held_out_rmse(args.filter, true_tire, test)
        report["identifiable"] = {
            "c2": float(tire.c2),
            "c3_over_c1": float(tire.c3 / tire.c1),
            "curve_error": friction_curve_error(tire, BurckhardtParams()),
        }
    write_json(os.path.join(out, "report.json"), report)
    plot_history(result.history, trainables, os.path.join(out, "tuning.png"))
    print(f"{result.message}; held-out loss {before['test']:.4g} -> {after['test']:.4g}; "
          f"wrote {out}/params.json, report.json, tuning.png")  # fmt: skip
    if not result.ok:
        print(f"vke tune: error: {result.message}")
        return 1
    return 0
