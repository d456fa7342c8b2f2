"""Benchmark the filters: LS and ND alone and the whole reproduction program, compile vs run.

Times (wall clock, this machine, float64 on the default JAX device), on the thesis manoeuvre
(3 s at 1 kHz, 3001 samples), offset e = 0.1:

- compile: `jax.jit(vmap(...)).lower(keys).compile()` for each batch size B;
- run: best of N calls of the compiled program, each followed by `block_until_ready`
  (the largest batch is timed once);
- each program draws the sensor noise for B seeds and runs the estimator(s) on each:
  `ls` (17-state LS EKF, thesis settings), `nd` (8-state ND EKF, default robust settings),
  `reproduction` (kinematic + LS + ND + thesis-ND, what `vke reproduce` runs per seed and
  offset);
- baseline, measured in the same run: the plain NumPy/SciPy filters of
  `benchmarks/numpy_baseline.py` (Python loops, finite-difference Jacobians) on the same
  record; "vs NumPy" is the NumPy per-run time over the JAX per-run time.

Run:  python benchmarks/bench_filters.py [--repeats 3] [--batches 1 64 1024] [--no-numpy]
"""

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import vke_jax as vke
from vke_jax.estimators import default_nd_model, for_forward_runs, get_estimators, run_ls, run_nd
from vke_jax.filters.models.linear_stochastic import LinearStochasticModel
from vke_jax.workflows.reproduction import THESIS_ESTIMATORS, _estimate_all

E = 0.1


def programs(traj):
    ls_model, nd_model = LinearStochasticModel(), default_nd_model()
    # The estimators as `reproduce` runs them (registry objects, no checkpointing).
    thesis = tuple(for_forward_runs(est.at_interval(1e-3))
                   for est in get_estimators(THESIS_ESTIMATORS))  # fmt: skip

    def ls(key):
        run = run_ls(traj, vke.sample_sensors(traj, key=key), E, model=ls_model)
        return run.estimate, run.diverged

    def nd(key):
        run = run_nd(traj, vke.sample_sensors(traj, key=key), E, model=nd_model)
        return run.estimate, run.diverged

    def reproduction(key):
        return _estimate_all(traj, jnp.asarray(E), vke.sample_sensors(traj, key=key), thesis,
                             None)  # fmt: skip

    return {"ls": ls, "nd": nd, "reproduction": reproduction}


def bench(fn, B, repeats):
    keys = jax.vmap(jax.random.key)(jnp.arange(B))
    start = time.perf_counter()
    compiled = jax.jit(jax.vmap(fn)).lower(keys).compile()
    compile_s = time.perf_counter() - start
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(keys))
        best = min(best, time.perf_counter() - start)
    return compile_s, best


def numpy_baseline(traj, z):
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import numpy_baseline as nb

    ts, inputs, z = np.asarray(traj.ts), np.asarray(traj.inputs), np.asarray(z)
    out = {}
    start = time.perf_counter()
    nb.run_ls(ts, inputs[:, 0], inputs[:, 1], z, E)
    out["ls"] = time.perf_counter() - start
    start = time.perf_counter()
    nb.run_nd(ts, inputs[:, 0], z[:, 1], z[:, 2], z, E)
    out["nd"] = time.perf_counter() - start
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="best of N (1 for the largest B)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--programs", nargs="+", default=["ls", "nd", "reproduction"])
    parser.add_argument("--no-numpy", action="store_true", help="skip the NumPy baseline")
    args = parser.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({os.cpu_count()} CPUs), "
          f"float64; thesis manoeuvre, 3 s at 1 kHz, e = {E}\n", flush=True)  # fmt: skip
    traj = vke.simulate(vke.VehicleParams(), vke.BurckhardtParams(), vke.ThesisManeuver())
    base = (
        {}
        if args.no_numpy
        else numpy_baseline(traj, vke.sample_sensors(traj, key=jax.random.key(0)))
    )
    if base:
        print("NumPy baseline (one run): " + ", ".join(f"{k} {v:.2f} s" for k, v in base.items()))
    fns = programs(traj)
    header = (f"{'program':<14}{'B':>6}{'compile [s]':>13}{'run [s]':>10}{'per run [ms]':>14}"
              f"{'runs/s':>10}{'vs B=1':>8}{'vs NumPy':>10}")  # fmt: skip
    print("\n" + header + "\n" + "-" * len(header), flush=True)
    largest = max(args.batches)
    for name in args.programs:
        single = None
        for B in args.batches:
            repeats = 1 if B == largest and B > 1 else args.repeats
            compile_s, run_s = bench(fns[name], B, repeats)
            per_run = run_s / B
            single = per_run if single is None else single
            vs_np = f"{base[name] / per_run:>10.1f}" if name in base else f"{'-':>10}"
            print(f"{name:<14}{B:>6d}{compile_s:>13.1f}{run_s:>10.3f}{1e3 * per_run:>14.2f}"
                  f"{B / run_s:>10.1f}{single / per_run:>8.1f}{vs_np}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
