"""Benchmark `simulate` on the thesis manoeuvre: compile vs run, scipy baseline, vmap throughput.

Times (wall clock, this machine, float64 on the default JAX device):

- JAX compile: `eqx.filter_jit(simulate).lower(...).compile()`; run: best of N calls of the
  compiled function, each followed by `block_until_ready`.
- scipy baseline, measured in the same process on the same vector field: `solve_ivp` (RK45
  and DOP853) calling the jitted `plant_dynamics` through NumPy, piecewise between the
  manoeuvre's jump times, at the same rtol/atol, saving at the same sample times. Its cost is
  mostly Python and per-call dispatch, which is the honest cost of "the same model in scipy".
- vmapped throughput: `jit(vmap(simulate))` over initial speeds vx0 around 25 m/s, runs/s,
  at batch sizes B (record_steps=False, so memory is the saved samples only).

Run:  python benchmarks/bench_simulate.py [--rate 1000] [--repeats 10] [--batches 1 64 1024]
"""

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

import vke_jax as vke


def _traced(module):
    """Python-float leaves as arrays, so they are traced rather than baked into the compile."""
    return jax.tree.map(lambda leaf: jnp.asarray(leaf, float), module)


def _best(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        times.append(time.perf_counter() - start)
    return min(times), out


def bench_single(rate, tol, repeats):
    vehicle, tire, maneuver = (
        _traced(vke.VehicleParams()),
        _traced(vke.BurckhardtParams()),
        _traced(vke.ThesisManeuver()),
    )
    x0 = vke.initial_state(25.0)

    def run(vehicle, tire, maneuver, x0):
        return vke.simulate(vehicle, tire, maneuver, x0, rate=rate, rtol=tol, atol=tol)

    start = time.perf_counter()
    compiled = eqx.filter_jit(run).lower(vehicle, tire, maneuver, x0).compile()
    compile_s = time.perf_counter() - start
    run_s, traj = _best(lambda: compiled(vehicle, tire, maneuver, x0), repeats)
    return compile_s, run_s, traj


def bench_scipy(ts, method, tol, repeats):
    vehicle, tire, maneuver = vke.VehicleParams(), vke.BurckhardtParams(), vke.ThesisManeuver()
    field = jax.jit(lambda x, d, tb, lam: vke.plant_dynamics(x, d, tb, lam, vehicle, tire)[0])
    jumps = [float(t) for t in np.asarray(maneuver.jump_times())]
    edges = [float(ts[0]), *[t for t in jumps if ts[0] < t < ts[-1]], float(ts[-1])]
    pieces = [
        (a, b, [float(v) for v in maneuver.inputs(0.5 * (a + b))], (ts >= a) & (ts <= b))
        for a, b in zip(edges[:-1], edges[1:], strict=True)
    ]
    x0 = np.asarray(vke.initial_state(25.0))
    field(jnp.asarray(x0), 0.0, 0.0, 1.0).block_until_ready()  # compile outside the timing

    def solve():
        x, out, nfev = x0, np.empty((ts.shape[0], 9)), 0
        for a, b, u, inside in pieces:
            sol = solve_ivp(
                lambda t, y, u=u: np.asarray(field(jnp.asarray(y), *u)),
                (a, b),
                x,
                method=method,
                rtol=tol,
                atol=tol,
                t_eval=ts[inside],
            )
            out[inside] = sol.y.T
            x, nfev = sol.y[:, -1], nfev + sol.nfev
        return out, nfev

    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        out, nfev = solve()
        best = min(best, time.perf_counter() - start)
    return best, out, nfev


def bench_vmap(rate, tol, batches, repeats):
    vehicle, tire, maneuver = (
        _traced(vke.VehicleParams()),
        _traced(vke.BurckhardtParams()),
        _traced(vke.ThesisManeuver()),
    )

    def run(vx0):
        x0 = vke.initial_state(vx0, vehicle)
        traj = vke.simulate(
            vehicle, tire, maneuver, x0, rate=rate, rtol=tol, atol=tol, record_steps=False
        )
        return traj.states

    batched = jax.jit(jax.vmap(run))
    rows = []
    for B in batches:
        vx0 = jnp.linspace(23.0, 27.0, B) if B > 1 else jnp.array([25.0])
        start = time.perf_counter()
        compiled = batched.lower(vx0).compile()
        compile_s = time.perf_counter() - start
        run_s, _ = _best(lambda vx0=vx0, compiled=compiled: compiled(vx0), repeats)
        rows.append((B, compile_s, run_s, B / run_s))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0, help="sample rate [Hz]")
    parser.add_argument("--tol", type=float, default=1e-8, help="rtol = atol for all solvers")
    parser.add_argument("--repeats", type=int, default=10, help="best of N")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    args = parser.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, float64; thesis manoeuvre,")
    print(f"3 s at {args.rate:g} Hz, rtol = atol = {args.tol:g}, best of {args.repeats}\n")

    compile_s, run_s, traj = bench_single(args.rate, args.tol, args.repeats)
    ts = np.asarray(traj.ts)
    print(f"{'solver':<28}{'compile [s]':>12}{'run [ms]':>12}{'vs JAX run':>12}"
          f"{'steps/nfev':>12}{'max|dx| vs JAX':>16}")  # fmt: skip
    steps = int(traj.stats.num_steps)
    print(f"{'vke_jax simulate (Tsit5)':<28}{compile_s:>12.2f}{1e3 * run_s:>12.2f}{1.0:>12.2f}"
          f"{steps:>12d}{0.0:>16.1e}")  # fmt: skip
    for method in ("RK45", "DOP853"):
        scipy_s, states, nfev = bench_scipy(ts, method, args.tol, max(1, args.repeats // 5))
        err = float(np.max(np.abs(states - np.asarray(traj.states))))
        print(f"{'scipy solve_ivp ' + method:<28}{'-':>12}{1e3 * scipy_s:>12.2f}"
              f"{scipy_s / run_s:>12.1f}{nfev:>12d}{err:>16.1e}")  # fmt: skip

    print(f"\n{'vmap over vx0, B':<20}{'compile [s]':>12}{'run [ms]':>12}{'runs/s':>12}")
    for B, c, r, throughput in bench_vmap(args.rate, args.tol, args.batches, 3):
        print(f"{B:<20d}{c:>12.2f}{1e3 * r:>12.1f}{throughput:>12.1f}")


if __name__ == "__main__":
    main()
