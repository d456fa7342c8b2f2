"""The LS design model's structured covariance propagation against the core's dense form.

`LinearStochasticModel.propagate_covariance` writes Phi P Phi^T + Qd for the model's
sparsity (12 force states in four triple integrators: a constant block of A, no dense 17x17
product); `FilterOptions(structured=False)` runs the dense form on the same model. Both LS
filter programs (thesis record, 3 s at 1 kHz, sensor noise for B seeds, vmapped) are
compiled first, then timed in interleaved rounds (best of each); the largest difference of
the estimates relative to each column's largest value is printed beside the ratio.

Run:  python benchmarks/bench_structure.py [--batches 1 64 1024] [--rounds 5]
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import vke_jax as vke
from vke_jax.estimators import run_ls
from vke_jax.filters.ekf import FilterOptions


def programs(traj, batch):
    keys = jax.vmap(jax.random.key)(jnp.arange(batch))
    compiled = {}
    for structured in (True, False):
        options = FilterOptions(structured=structured)

        def one(key, options=options):
            run = run_ls(traj, vke.sample_sensors(traj, key=key), 0.5, options=options)
            return run.estimate

        fn = jax.jit(jax.vmap(one))
        start = time.perf_counter()
        out = jax.block_until_ready(fn(keys))
        compiled[structured] = (fn, time.perf_counter() - start, np.asarray(out))
    return keys, compiled


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    traj = vke.simulate(vke.VehicleParams(), vke.BurckhardtParams(), vke.ThesisManeuver())
    print("LS filter, thesis record (3001 samples), per run; structured vs dense "
          f"({jax.devices()[0].platform}, {len(jax.devices())} device(s))")  # fmt: skip
    print("| B | compile + first run [s] structured / dense | per run [ms] structured / dense "
          "| dense / structured | max rel. difference |")  # fmt: skip
    print("|---|---|---|---|---|")
    for batch in args.batches:
        keys, compiled = programs(traj, batch)
        best = {True: np.inf, False: np.inf}
        for _ in range(args.rounds):
            for structured, (fn, _, _) in compiled.items():
                start = time.perf_counter()
                jax.block_until_ready(fn(keys))
                best[structured] = min(best[structured], time.perf_counter() - start)
        a, b = compiled[True][2], compiled[False][2]
        scale = np.max(np.abs(b), axis=(0, 1))
        diff = float(np.max(np.abs(a - b) / np.where(scale > 0, scale, 1.0)))
        per = {s: 1e3 * best[s] / batch for s in best}
        print(f"| {batch} | {compiled[True][1]:.1f} / {compiled[False][1]:.1f} | "
              f"{per[True]:.2f} / {per[False]:.2f} | {per[False] / per[True]:.2f}x | "
              f"{diff:.1e} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
