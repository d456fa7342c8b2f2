"""`vke montecarlo`: a Monte-Carlo batch of runs, per-run metrics, consistency and figures.

Writes DIR/metrics.json (batch size, timings, devices and, per estimator, RMSE mean/p95,
divergences, ANEES/ANIS with their 95% chi-square bounds), DIR/runs.csv (one row per run
and estimator) and, unless --no-figures, DIR/envelopes.png, DIR/consistency.png and
DIR/rmse_hist.png.

Devices: `--devices K` with K > 1 on CPU sets `jax.config.update("jax_num_cpu_devices", K)`
at the start of the command, before JAX initialises its backend (afterwards the device count
is fixed for the life of the process; the command then says so). On a GPU host K counts GPUs.
"""

import argparse
import csv
import os
import time

import numpy as np

from ..io import ensure_writable_dir, write_json
from ..vehicle.maneuvers import MANEUVERS
from ._args import parse_offsets

NAME = "montecarlo"
FIGURES = ("envelopes.png", "consistency.png", "rmse_hist.png")


def add_parser(subparsers) -> None:
    """Register `vke montecarlo`."""
    p = subparsers.add_parser(
        NAME,
        help="Monte-Carlo runs of the estimators: per-run metrics, NEES/NIS, figures",
        description="Simulate N runs (offsets e, noise seed i for run i), run the chosen "
        "estimators in one compiled program per chunk, sharded over --devices, and write "
        "metrics.json, runs.csv and figures to --out.",
    )
    p.add_argument("--runs", type=int, default=64, help="number of runs N (64)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--offsets", type=parse_offsets, default=None,
                       help="comma-separated offsets e, cycled over the runs")  # fmt: skip
    group.add_argument("--offset-range", type=_range, default=None,
                       help="A:B, offsets drawn uniformly in [A, B] (default 0:1)")  # fmt: skip
    p.add_argument("--maneuver", choices=sorted(MANEUVERS), default="thesis")
    p.add_argument("--estimators", type=_names, default=("nd",),
                   help="comma-separated, from kinematic,ls,nd (nd)")  # fmt: skip
    p.add_argument("--devices", type=int, default=1, help="JAX devices to shard over (1)")
    p.add_argument("--chunk", type=int, default=None, help="runs per chunk (64 per device)")
    p.add_argument("--keep", type=int, default=8, help="runs whose trajectories are plotted (8)")
    p.add_argument("--rate", type=float, default=1000.0, help="sensor rate [Hz] (1000)")
    p.add_argument("--duration", type=float, default=3.0, help="run length [s] (3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the offset draw (0)")
    p.add_argument("--out", default="montecarlo", help="output directory (./montecarlo)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def _range(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"offset range must be A:B like 0:1, got {text!r}"
        ) from None
    if not a <= b:
        raise argparse.ArgumentTypeError(f"offset range A:B needs A <= B, got {text!r}")
    return a, b


def _names(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def set_cpu_devices(count: int) -> None:
    """Ask JAX for `count` CPU devices; must run before JAX initialises its backend.

    Raises:
        ValueError: when the backend is already initialised with fewer devices.
    """
    import jax
    from jax._src import xla_bridge

    if count < 1:
        raise ValueError(f"--devices must be >= 1, got {count}.")
    if not xla_bridge.backends_are_initialized():
        if count > 1:
            jax.config.update("jax_num_cpu_devices", count)
        return
    have = len(jax.devices())
    if count > have:
        raise ValueError(
            f"--devices {count}: JAX is already initialised with {have} device(s) in this "
            "process, so no more can be added; start a fresh process (or set "
            f"XLA_FLAGS=--xla_force_host_platform_device_count={count})."
        )


def _batch(args):
    if args.runs < 1:
        raise ValueError(f"--runs must be >= 1, got {args.runs}.")
    if args.offsets is not None:
        e = np.resize(np.asarray(args.offsets, float), args.runs)
        how = {"list": list(args.offsets)}
    else:
        import jax

        a, b = args.offset_range or (0.0, 1.0)
        key = jax.random.key(args.seed)
        e = np.asarray(jax.random.uniform(key, (args.runs,), minval=a, maxval=b), float)
        how = {"uniform": [a, b], "seed": args.seed}
    return e, np.arange(args.runs), how


def write_runs_csv(path: str, result) -> None:
    """One row per run and estimator: run, e, seed, vx0, estimator, rmse_*, ..., diverged."""
    from .._constants import ESTIMATE_NAMES

    columns = ["run", "e", "seed", "vx0", "estimator", *[f"rmse_{q}" for q in ESTIMATE_NAMES],
               "nees_mean", "nis_mean", "lam_rmse", "lam_recovery_time", "diverged_time",
               "nonfinite", "diverged"]  # fmt: skip

    def cell(v):
        v = float(v)
        return "" if not np.isfinite(v) else repr(v)

    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for name in result.estimators:
            run = result.per_run[name]
            for i in range(result.runs):
                writer.writerow(
                    [i, repr(float(result.offsets[i])), int(result.seeds[i]),
                     repr(float(result.vx0[i])), name, *[cell(v) for v in run["rmse"][i]],
                     cell(run["nees_mean"][i]), cell(run["nis_mean"][i]),
                     cell(run["lam_rmse"][i]), cell(run["lam_recovery_time"][i]),
                     cell(run["diverged_time"][i]), int(run["nonfinite"][i]),
                     int(run["diverged"][i])]
                )  # fmt: skip


def write_figures(result, out: str) -> list[str]:
    """Error envelopes, ANEES/ANIS with bounds, RMSE histograms; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .._constants import ESTIMATE_NAMES
    from ..evaluation.consistency import chi2_bounds
    from ..workflows.montecarlo import NEES_DOF, NIS_DOF

    ts = result.ts
    names = result.estimators
    units = {"vx": "m/s", "vy": "m/s", "r": "rad/s"}
    paths = []

    fig, axes = plt.subplots(3, len(names), figsize=(4.5 * len(names), 8), squeeze=False,
                             sharex=True)  # fmt: skip
    for col, name in enumerate(names):
        step = result.per_step[name]
        for row, q in enumerate(("vx", "vy", "r")):
            ax = axes[row, col]
            j = ESTIMATE_NAMES.index(q)
            if result.kept is not None:
                err = result.kept[name]["estimate"][..., j] - result.kept["truth"][..., j]
                ax.plot(ts, err.T, lw=0.5, alpha=0.6)
            mean, std = step["err_mean"][:, j], step["err_std"][:, j]
            ax.fill_between(ts, mean - 2 * std, mean + 2 * std, color="k", alpha=0.15,
                            label="mean ± 2 std (all runs)")  # fmt: skip
            ax.plot(ts, mean, "k", lw=1)
            ax.set_ylabel(f"{q} error [{units[q]}]")
            ax.set_title(name if row == 0 else "")
            if row == 2:
                ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize="small")
    fig.tight_layout()
    paths.append(os.path.join(out, "envelopes.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    filters = [n for n in names if n in NEES_DOF]
    fig, axes = plt.subplots(2, max(1, len(filters)), figsize=(4.5 * max(1, len(filters)), 6),
                             squeeze=False)  # fmt: skip
    for col, name in enumerate(filters):
        step = result.per_step[name]
        n_ok = step["runs_ok"]
        for row, (stat, dof) in enumerate((("nees", NEES_DOF[name]), ("nis", NIS_DOF[name]))):
            ax = axes[row, col]
            ax.semilogy(ts, step["a" + stat], lw=0.8, label=f"A{stat.upper()} ({n_ok} runs)")
            if n_ok > 0:
                lo, hi = chi2_bounds(n_ok, dof)
                ax.axhline(lo, color="r", ls="--", lw=0.8, label="95% bounds")
                ax.axhline(hi, color="r", ls="--", lw=0.8)
            ax.set_title(f"{name}: A{stat.upper()} (dof {dof})")
            ax.set_xlabel("t [s]")
            ax.legend(fontsize="small")
    fig.tight_layout()
    paths.append(os.path.join(out, "consistency.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(len(names), 3, figsize=(12, 3 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        run = result.per_run[name]
        ok = ~run["diverged"]
        for col, q in enumerate(("vx", "vy", "r")):
            ax = axes[row, col]
            values = run["rmse"][ok, ESTIMATE_NAMES.index(q)]
            values = values[np.isfinite(values)]
            if values.size:
                ax.hist(values, bins=min(30, max(5, values.size // 4)))
            ax.set_title(f"{name}: RMSE {q} [{units[q]}]")
    fig.tight_layout()
    paths.append(os.path.join(out, "rmse_hist.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def run(args: argparse.Namespace) -> int:
    """Run `vke montecarlo`."""
    # First: the device count (only possible before JAX's backend starts), then the checks.
    set_cpu_devices(args.devices)
    from ..workflows.montecarlo import ESTIMATORS, monte_carlo

    unknown = [n for n in args.estimators if n not in ESTIMATORS]
    if unknown or not args.estimators:
        raise ValueError(f"--estimators: unknown {unknown}; choose from {','.join(ESTIMATORS)}.")
    if args.keep < 0:
        raise ValueError(f"--keep must be >= 0, got {args.keep}.")
    out = ensure_writable_dir(args.out)
    e, seeds, how = _batch(args)
    maneuver = MANEUVERS[args.maneuver]()
    start = time.perf_counter()
    result = monte_carlo(
        e, seeds, estimators=args.estimators, maneuver=maneuver, devices=args.devices,
        chunk_size=args.chunk, keep=args.keep, rate=args.rate, duration=args.duration,
        progress=not args.no_progress,
    )  # fmt: skip
    wall_s = time.perf_counter() - start
    metrics = {
        "runs": result.runs,
        "wall_s": wall_s,
        "runs_per_s": result.runs / result.run_s if result.run_s > 0 else None,
        "compile_s": result.compile_s,
        "run_s": result.run_s,
        "devices": result.devices,
        "chunk": result.chunk_size,
        "maneuver": args.maneuver,
        "offsets": how,
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "window": list(result.window),
        "per_estimator": result.summary(),
    }
    write_json(os.path.join(out, "metrics.json"), metrics)
    write_runs_csv(os.path.join(out, "runs.csv"), result)
    if not args.no_figures:
        write_figures(result, out)
    print(
        f"{result.runs} runs on {result.devices} device(s): compile {result.compile_s:.1f} s, "
        f"{metrics['runs_per_s'] or 0:.1f} runs/s; wrote {out}/metrics.json, {out}/runs.csv"
        + ("" if args.no_figures else " and figures")
    )
    return 0
