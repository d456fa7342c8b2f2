"""Benchmark registered estimators against each other: nd_static (4 states) vs nd (8 states).

On the thesis manoeuvre (3 s at 1 kHz, 3001 samples; wall clock, float64, default device):

- cost: a jitted, vmapped batch of B runs (default 16 seeds, e = 0.5), each drawing its
  sensor noise and running the estimator with `run_record`: compile time
  (`jax.jit(vmap(...)).lower(keys).compile()`) and run time (best of N rounds, each call
  followed by `block_until_ready`; all programs are compiled first, then timed in
  interleaved rounds so that a change of the machine's load hits them alike), per run;
  "vs <baseline>" is the ratio to the first estimator named (`nd` by default), measured in
  the same run;
- accuracy: RMSE over t in [0.5, 3] s of vx, vy, r, the four tire forces and lambda, mean
  over seeds (the runs that diverged excluded from the mean and counted), at each thesis
  offset e (default 0.1, 0.3, 0.5, 1; 8 seeds each, all in one vmapped program per
  estimator).

Run:  python benchmarks/bench_estimators.py [--batch 16] [--seeds 8] [--repeats 5]
          [--estimators nd nd_static ls] [--offsets 0.1 0.3 0.5 1] [--json PATH]
"""

import argparse
import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from _timing import interleaved_best

import vke_jax as vke
from vke_jax.evaluation.metrics import rmse, window_mask

E_COST = 0.5
WINDOW = (0.5, 3.0)
COLUMNS = ("vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr", "lam")
UNITS = ("m/s", "m/s", "rad/s", "N", "N", "N", "N", "-")


def compiled_cost_program(est, traj, B):
    """(compiled program, its keys, compile [s]) of a jitted vmap over B seeds at E_COST."""

    def one(key):
        run = est.run_record(traj, vke.sample_sensors(traj, key=key), E_COST)
        return run.estimate, run.lam, run.diverged

    keys = jax.vmap(jax.random.key)(jnp.arange(B))
    start = time.perf_counter()
    compiled = jax.jit(jax.vmap(one)).lower(keys).compile()
    return compiled, keys, time.perf_counter() - start


def accuracy(est, traj, seeds, offsets):
    """Per offset: mean RMSE over the non-diverged seeds (8 columns), diverged count."""
    mask = window_mask(traj.ts, WINDOW)
    truth = jnp.concatenate([traj.states[:, :3], traj.forces, traj.lam[:, None]], axis=-1)

    def one(key, e):
        run = est.run_record(traj, vke.sample_sensors(traj, key=key), e)
        estimate = jnp.concatenate([run.estimate, run.lam[:, None]], axis=-1)
        return rmse(estimate, truth, mask), run.diverged

    keys = jax.vmap(jax.random.key)(jnp.arange(seeds))
    grid_keys = jnp.tile(keys, len(offsets))  # offset-major: [e0 x seeds, e1 x seeds, ...]
    grid_e = jnp.repeat(jnp.asarray(offsets, float), seeds)
    start = time.perf_counter()
    errors, diverged = jax.block_until_ready(jax.jit(jax.vmap(one))(grid_keys, grid_e))
    wall = time.perf_counter() - start
    errors = np.asarray(errors).reshape(len(offsets), seeds, len(COLUMNS))
    diverged = np.asarray(diverged).reshape(len(offsets), seeds)
    rows = []
    for i, e in enumerate(offsets):
        ok = ~diverged[i]
        mean = errors[i][ok].mean(axis=0) if ok.any() else np.full(len(COLUMNS), np.nan)
        rows.append({"e": float(e), "diverged": int(diverged[i].sum()), "seeds": seeds,
                     "rmse": dict(zip(COLUMNS, map(float, mean), strict=True))})  # fmt: skip
    return rows, wall


def fmt(v):
    if not np.isfinite(v):
        return "-"
    return f"{v:.4f}" if abs(v) < 1 else f"{v:.1f}"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--estimators", nargs="+", default=["nd", "nd_static"],
                        help="registered names; the first is the ratios' baseline")  # fmt: skip
    parser.add_argument("--batch", type=int, default=16, help="B of the cost program")
    parser.add_argument("--repeats", type=int, default=5, help="best of N rounds")
    parser.add_argument("--seeds", type=int, default=8, help="seeds per offset (accuracy)")
    parser.add_argument("--offsets", type=float, nargs="+", default=[0.1, 0.3, 0.5, 1.0])
    parser.add_argument("--rate", type=float, default=1000.0, help="sample rate [Hz]")
    parser.add_argument("--duration", type=float, default=3.0, help="record length [s]")
    parser.add_argument("--no-accuracy", action="store_true", help="time only")
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON")
    args = parser.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({os.cpu_count()} CPUs), "
          f"float64; thesis manoeuvre, {args.duration:g} s at {args.rate:g} Hz\n",
          flush=True)  # fmt: skip
    traj = vke.simulate(vke.VehicleParams(), vke.BurckhardtParams(), vke.ThesisManeuver(),
                        rate=args.rate, duration=args.duration)  # fmt: skip
    ests = [vke.get_estimator(n) for n in args.estimators]
    base = args.estimators[0]
    out = {"jax": jax.__version__, "platform": jax.devices()[0].platform,
           "cpus": os.cpu_count(), "rate": args.rate, "duration": args.duration,
           "samples": int(traj.ts.shape[0]), "batch": args.batch, "e_cost": E_COST,
           "window": list(WINDOW), "cost": {}, "accuracy": {}}  # fmt: skip

    header = (f"{'estimator':<12}{'states':>7}{'B':>5}{'compile [s]':>13}{'run [s]':>10}"
              f"{'per run [ms]':>14}{'compile vs ' + base:>{13 + len(base)}}"
              f"{'run vs ' + base:>{10 + len(base)}}")  # fmt: skip
    print(f"Cost: jit(vmap) over B = {args.batch} seeds, e = {E_COST}, best of "
          f"{args.repeats} interleaved rounds")  # fmt: skip
    programs, compile_times = [], []
    for est in ests:
        compiled, keys, compile_s = compiled_cost_program(est, traj, args.batch)
        programs.append((compiled, keys))
        compile_times.append(compile_s)
        print(f"  compiled {est.name} in {compile_s:.1f} s", flush=True)
    run_times = interleaved_best([functools.partial(c, k) for c, k in programs], args.repeats)
    print(header + "\n" + "-" * len(header), flush=True)
    for est, compile_s, run_s in zip(ests, compile_times, run_times, strict=True):
        per_run = run_s / args.batch
        out["cost"][est.name] = {"states": len(est.model.state_names), "compile_s": compile_s,
                                 "run_s": run_s, "per_run_ms": 1e3 * per_run}  # fmt: skip
        ref = out["cost"][base]
        print(f"{est.name:<12}{len(est.model.state_names):>7d}{args.batch:>5d}"
              f"{compile_s:>13.1f}{run_s:>10.3f}{1e3 * per_run:>14.2f}"
              f"{compile_s / ref['compile_s']:>{13 + len(base)}.2f}"
              f"{1e3 * per_run / ref['per_run_ms']:>{10 + len(base)}.2f}", flush=True)  # fmt: skip
    del programs

    if not args.no_accuracy:
        print(f"\nAccuracy: RMSE over t in [{WINDOW[0]}, {WINDOW[1]}] s, mean over "
              f"{args.seeds} seeds (diverged runs excluded and counted)")  # fmt: skip
        names = [f"{c} [{u}]" for c, u in zip(COLUMNS, UNITS, strict=True)]
        header = (f"{'estimator':<12}{'e':>5}" + "".join(f"{n:>14}" for n in names)
                  + f"{'diverged':>10}")  # fmt: skip
        print(header + "\n" + "-" * len(header), flush=True)
        for est in ests:
            rows, wall = accuracy(est, traj, args.seeds, args.offsets)
            out["accuracy"][est.name] = {"rows": rows, "wall_s": wall}
            for row in rows:
                print(f"{est.name:<12}{row['e']:>5g}"
                      + "".join(f"{fmt(row['rmse'][c]):>14}" for c in COLUMNS)
                      + f"{row['diverged']:>6d}/{row['seeds']}", flush=True)  # fmt: skip
            print(f"{'':<12}(compile + run of {len(rows) * args.seeds} lanes: {wall:.1f} s)",
                  flush=True)  # fmt: skip
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
