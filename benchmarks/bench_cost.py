"""Benchmark the filters against the machine: XLA cost analysis vs a measured matmul ceiling.

For each filter program (vmapped over B seeds, thesis manoeuvre, 1 kHz, e = 0.1):

- flops per step from XLA's cost analysis, `jax.jit(f).lower(keys).compile()
  .cost_analysis()["flops"]` (a dict in jax 0.10.2). XLA's `HloCostAnalysis` counts the
  body of a while loop (a `lax.scan`) once, whatever its trip count: the script checks this
  by analysing the program at T = 3001 and 2T = 6001 samples (F(2T) - F(T) is only the work
  outside the loop that scales with T, such as the sensor noise). So one step of the scan
  costs about F_step = 2 F(T) - F(2T) (the loop body plus the fixed work outside the loop:
  an upper bound), and a whole run about F_run = F(T) + (T - 1) F_step;
- the run time (best of N, compile excluded) and the achieved rate F_run / run time;
- the ceiling: the best rate of a jitted batched float64 `jnp.matmul`, (b, n, n) x (b, n, n)
  for the filters' sizes n = 8 (ND) and 17 (LS) and square n = 64, 256, 1024, each timed
  over repeats (flops = 2 n^3 b), measured before and after the filters.

Programs: `ls` (thesis LS, 17 states), `nd` (default ND, 8 states, 12-way split update for
the first 20 samples: its cost analysis is dominated by the split loop, so its flops per step
are taken from `nd-plain`, which undercounts the 20 split samples), and `nd-plain` (default
ND model with the plain update everywhere, `FilterOptions()`).

Run:  python benchmarks/bench_cost.py [--batch 64] [--repeats 5]
"""

import argparse
import os
import time

import bench_filters  # a sibling script: benchmarks/ is on sys.path when run
import jax
import jax.numpy as jnp
import numpy as np

import vke_jax as vke
from vke_jax.estimators import default_nd_model, run_nd
from vke_jax.filters.ekf import FilterOptions

E = bench_filters.E  # the same runs as bench_filters.py


def flops_of(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax: one dict per computation
        cost = cost[0]
    return float(cost["flops"])


def best_time(fn, args, repeats, min_total=0.2):
    jax.block_until_ready(fn(*args))
    best, total, count = np.inf, 0.0, 0
    while count < repeats or total < min_total:
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        elapsed = time.perf_counter() - start
        best, total, count = min(best, elapsed), total + elapsed, count + 1
    return best


def ceiling(repeats):
    """[(label, GFLOP/s)] of jitted batched float64 matmuls."""
    cases = [(8, 64), (8, 4096), (17, 64), (17, 4096), (64, 64), (256, 1), (1024, 1)]
    rows = []
    for n, b in cases:
        key_a, key_b = jax.random.split(jax.random.key(n * 100003 + b))
        shape = (b, n, n) if b > 1 else (n, n)
        a = jax.random.normal(key_a, shape, dtype=jnp.float64)
        c = jax.random.normal(key_b, shape, dtype=jnp.float64)
        fn = jax.jit(jnp.matmul)
        seconds = best_time(fn, (a, c), repeats)
        rows.append(
            (f"({b}, {n}, {n})" if b > 1 else f"({n}, {n})", 2.0 * n**3 * b / seconds / 1e9)
        )
    return rows


def programs(traj):
    """`bench_filters.py`'s `ls` and `nd` programs, and `nd-plain`: the default ND model with
    the plain update everywhere (`FilterOptions()`)."""
    shared = bench_filters.programs(traj)
    nd_model, plain = default_nd_model(), FilterOptions()

    def nd_plain(key):
        run = run_nd(traj, vke.sample_sensors(traj, key=key), E, model=nd_model, options=plain)
        return run.estimate, run.diverged

    return {"ls": shared["ls"], "nd": shared["nd"], "nd-plain": nd_plain}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    B = args.batch
    print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({os.cpu_count()} CPUs), "
          f"float64; thesis manoeuvre, 1 kHz, e = {E}, B = {B}\n", flush=True)  # fmt: skip

    before = ceiling(args.repeats)
    print("matmul ceiling (before the filters), GFLOP/s: "
          + ", ".join(f"{label} {g:.2f}" for label, g in before), flush=True)  # fmt: skip

    keys = jax.vmap(jax.random.key)(jnp.arange(B))
    trajs = {d: vke.simulate(vke.VehicleParams(), vke.BurckhardtParams(), vke.ThesisManeuver(),
                             duration=d) for d in (3.0, 6.0)}  # fmt: skip
    T = int(trajs[3.0].ts.shape[0])
    T2 = int(trajs[6.0].ts.shape[0])
    fns = {d: programs(t) for d, t in trajs.items()}
    measured = {}
    for name in ("ls", "nd", "nd-plain"):
        compiled = jax.jit(jax.vmap(fns[3.0][name])).lower(keys).compile()
        f1 = flops_of(compiled)
        f2 = flops_of(jax.jit(jax.vmap(fns[6.0][name])).lower(keys).compile())
        run_s = best_time(compiled, (keys,), args.repeats)
        measured[name] = (f1, f2, run_s)

    after = ceiling(args.repeats)
    print("matmul ceiling (after the filters),  GFLOP/s: "
          + ", ".join(f"{label} {g:.2f}" for label, g in after), flush=True)  # fmt: skip
    peak = max(g for _, g in before + after)
    small = {label: max(g1, g2) for (label, g1), (_, g2) in zip(before, after, strict=True)}
    print(f"ceiling used: {peak:.2f} GFLOP/s (best of all sizes, before and after)\n")

    header = (f"{'program':<10}{'F(T) [Mflop]':>14}{'F(2T)-F(T) per sample/run':>27}"
              f"{'flops/step/run':>16}{'run [s]':>10}{'GFLOP/s':>10}{'of ceiling':>12}"
              f"{'of b x n^3':>12}")  # fmt: skip
    print(header + "\n" + "-" * len(header))
    for name in ("ls", "nd", "nd-plain"):
        f1, f2, run_s = measured[name]
        scaling = (f2 - f1) / ((T2 - T) * B)
        step_src = "nd-plain" if name == "nd" else name
        g1, g2, _ = measured[step_src]
        step = (2 * g1 - g2) / B
        total = f1 + (T - 1) * step * B
        rate = total / run_s / 1e9
        n = 17 if name == "ls" else 8
        ref = small[f"({B}, {n}, {n})"] if f"({B}, {n}, {n})" in small else np.nan
        print(f"{name:<10}{f1 / 1e6:>14.2f}{scaling:>27.0f}{step:>16.0f}{run_s:>10.3f}"
              f"{rate:>10.3f}{rate / peak:>12.1%}{rate / ref:>12.1%}")  # fmt: skip
    print(
        f"\nT = {T}; 'of b x n^3' is against the batched ({B}, n, n) matmul of the filter's "
        "state size (n = 17 LS, 8 ND)."
    )
    print(
        "flops/step/run = (2 F(T) - F(2T)) / B: XLA counts each scan body once; 'nd' uses "
        "the nd-plain step (its first 20 split samples are undercounted)."
    )


if __name__ == "__main__":
    main()
