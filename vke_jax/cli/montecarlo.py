"""`vke montecarlo`: a Monte-Carlo batch of runs, per-run metrics, consistency and figures.

Writes DIR/metrics.json (batch size, timings, devices and, per estimator, RMSE mean/p95,
divergences, ANEES/ANIS with their 95% chi-square bounds), DIR/runs.csv (one row per run
and estimator) and, unless --no-figures, DIR/envelopes.png, DIR/consistency.png and
DIR/rmse_hist.png. The files are staged in a temporary folder next to DIR and moved in at
the end (`io.staged_dir`): a failed or interrupted run leaves an existing DIR as it was.

Devices: `--devices K` with K > 1 on CPU sets `jax.config.update("jax_num_cpu_devices", K)`
at the start of the command, before JAX initialises its backend (afterwards the device count
is fixed for the life of the process; the command then says so). On a GPU host K counts GPUs.
Without `--devices` a single process uses one device per CPU core it may run on (at most
--runs; on an accelerator host, every accelerator up to that count): one XLA CPU device keeps
about 1.3 of 2 cores busy, and two devices ran the ND pipeline 1.4-1.7x faster on the 2-core
box (benchmarks/README.md). With `--coordinator` each process keeps 1 device unless told.

Many hosts: start the same command on every host with `--coordinator HOST:PORT` (process
0's address and a free port), `--num-processes N` and `--process-id I` (0..N-1), or with
`--coordinator auto` under SLURM (`jax.distributed.initialize()` finds all three). Every
process builds the same batch, runs its share on its `--devices` (per process), and process
0 writes the files; the others write nothing. Keep every other argument identical.
"""

import argparse
import os
import time

import numpy as np

from .._host import usable_cores
from ..io import ensure_writable_dir, staged_dir, write_json
from ..vehicle.maneuvers import MANEUVERS
from ._args import parse_offsets
from ._log_files import add_vehicle_argument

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
                   help="comma-separated registered estimators, e.g. kinematic,ls,nd,nd_static "
                   "(nd)")  # fmt: skip
    p.add_argument("--devices", type=int, default=None,
                   help="JAX devices to shard over (default: one per usable CPU core, at most "
                        "--runs; 1 per process with --coordinator)")  # fmt: skip
    p.add_argument("--chunk", type=int, default=None, help="runs per chunk (64 per device)")
    p.add_argument("--keep", type=int, default=8, help="runs whose trajectories are plotted (8)")
    p.add_argument("--rate", type=float, default=1000.0, help="sensor rate [Hz] (1000)")
    p.add_argument("--duration", type=float, default=3.0, help="run length [s] (3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the offset draw (0)")
    p.add_argument("--out", default="montecarlo", help="output directory (./montecarlo)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--tire", metavar="FILE.tir",
                   help="a Magic Formula 6.1/6.2 tyre (.tir) for the plant and every tire "
                   "design model (nd), instead of the thesis' Burckhardt curve")  # fmt: skip
    add_vehicle_argument(p)
    dist = p.add_argument_group(
        "many hosts",
        "one process per host, all started with the same arguments but --process-id; "
        "process 0 writes the files",
    )
    dist.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                      help="process 0's address and a free port, or 'auto' under SLURM "
                      "(jax.distributed.initialize() without arguments)")  # fmt: skip
    dist.add_argument("--num-processes", type=int, default=None, metavar="N",
                      help="number of processes (with HOST:PORT)")  # fmt: skip
    dist.add_argument("--process-id", type=int, default=None, metavar="I",
                      help="this process's index, 0..N-1 (with HOST:PORT)")  # fmt: skip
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


def default_devices(args: argparse.Namespace) -> int:
    """The device count `vke montecarlo` asks for when `--devices` is left out: one per
    usable core, at most `--runs`; 1 per process in a multi-process run."""
    if args.coordinator is not None:
        return 1
    return max(1, min(usable_cores(), args.runs))


def set_cpu_devices(count: int, *, strict: bool = True) -> int:
    """Ask JAX for `count` CPU devices; must run before JAX initialises its backend.

    Args:
        count: the devices wanted. strict: an explicit `--devices` (an error when JAX
            already runs with fewer); otherwise a default that takes what there is.

    Returns:
        The device count to run on (on an accelerator host: its accelerators, up to count).

    Raises:
        ValueError: when strict and the backend is already initialised with fewer devices.
    """
    import jax
    from jax._src import xla_bridge

    if count < 1:
        raise ValueError(f"--devices must be >= 1, got {count}.")
    if not xla_bridge.backends_are_initialized():
        if count > 1:
            jax.config.update("jax_num_cpu_devices", count)
        # A default of several devices: the host's accelerators, if any, are what there is
        # (this starts the backend, so never before joining other processes: 1 there).
        return count if strict or count == 1 else min(count, len(jax.devices()))
    have = len(jax.devices())
    if not strict:
        return min(count, have)
    if count > have:
        raise ValueError(
            f"--devices {count}: JAX is already initialised with {have} device(s) in this "
            "process, so no more can be added; start a fresh process (or set "
            f"XLA_FLAGS=--xla_force_host_platform_device_count={count})."
        )
    return count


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


def save_figures(result, out: str) -> list[str]:
    """Save `plots.montecarlo.montecarlo_figures` as PNG files in `out`; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display needed
    from ..plots import save_figures as save
    from ..plots.montecarlo import montecarlo_figures

    return save(montecarlo_figures(result), out, dpi=110)


def run(args: argparse.Namespace) -> int:
    """Run `vke montecarlo`."""
    # First: the device count (only possible before JAX's backend starts), then the checks.
    if args.devices is None:
        devices = set_cpu_devices(default_devices(args), strict=False)
    else:
        devices = set_cpu_devices(args.devices)
    from ..workflows.montecarlo import distributed

    # Also before the backend starts: join the other processes (a no-op without them).
    several = distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    writer = distributed.is_writer()
    from ..estimators import estimator_names
    from ..io.montecarlo import write_runs_csv
    from ..workflows.montecarlo import monte_carlo

    known = estimator_names()
    unknown = [n for n in args.estimators if n not in known]
    if unknown or not args.estimators:
        raise ValueError(f"--estimators: unknown {unknown}; choose from {','.join(known)}.")
    if args.keep < 0:
        raise ValueError(f"--keep must be >= 0, got {args.keep}.")
    out = ensure_writable_dir(args.out) if writer else args.out
    e, seeds, how = _batch(args)
    maneuver = MANEUVERS[args.maneuver]()
    from ..estimators import get_estimators
    from ._log_files import vehicle_options
    from ._tire import load_tire, with_tire

    vehicle, tire, estimators, vehicle_record = vehicle_options(
        args, args.estimators, tire_of=lambda v: load_tire(args, v))  # fmt: skip
    estimators = estimators if tire is None else with_tire(get_estimators(estimators), tire)
    start = time.perf_counter()
    result = monte_carlo(
        e, seeds, estimators=estimators, maneuver=maneuver, vehicle=vehicle, tire=tire,
        devices=None if several else devices,  # several: every device of every process
        chunk_size=args.chunk, keep=args.keep, rate=args.rate, duration=args.duration,
        progress=not args.no_progress,
    )  # fmt: skip
    wall_s = time.perf_counter() - start
    if not writer:
        import jax

        print(f"process {jax.process_index()} of {jax.process_count()}: ran its share of "
              f"{result.runs} runs; process 0 writes {args.out}")  # fmt: skip
        return 0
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
    if vehicle_record is not None:  # --vehicle: the car the plant and the filters ran with
        metrics["vehicle"] = vehicle_record
    # Staged: a failure while writing leaves an existing --out folder as it was.
    with staged_dir(out) as stage:
        write_json(os.path.join(stage, "metrics.json"), metrics)
        write_runs_csv(os.path.join(stage, "runs.csv"), result)
        if not args.no_figures:
            save_figures(result, stage)
    print(
        f"{result.runs} runs on {result.devices} device(s): compile {result.compile_s:.1f} s, "
        f"{metrics['runs_per_s'] or 0:.1f} runs/s; wrote {out}/metrics.json, {out}/runs.csv"
        + ("" if args.no_figures else " and figures")
    )
    return 0
