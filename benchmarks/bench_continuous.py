"""Benchmark the continuous-time (Kalman-Bucy) filter mode against `run_filter`.

On the thesis manoeuvre (3 s at 1 kHz), wall clock on this machine, float64:

1. per-run time of `run_continuous_filter` vs the continuous-discrete `run_filter`, LS
   (thesis settings) and ND (robust defaults), at B = 1 and B = 8 seeds (vmapped), e = 0.1;
   compile timed apart, run = best of --repeats calls with `block_until_ready`. A vmapped
   adaptive solve advances all runs together until the slowest is done, so B = 8 costs
   8 lanes x (most steps of any run);
2. Table-3-like step statistics (accepted/rejected steps, min and mean step) at the thesis'
   tolerance 8e-4 and tighter, for both forms (information = default, covariance = the
   thesis'), seed 0, e = 0.1; the thesis' ode45 gave LS min 5.02e-13 s, mean 6.66e-5 s,
   ND min 1.91e-18 s, mean 3.20e-5 s;
3. RMSE over t in [0.5, 3] s of the continuous mode beside the default mode, per offset,
   mean over --seeds seeds (and divergence counts).

Run:  python benchmarks/bench_continuous.py [--repeats 2] [--seeds 2] [--skip-errors]
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import vke_jax as vke
from vke_jax.estimators import (
    CONTINUOUS_ND_SUSPENSION_P0,
    DEFAULT_ND_OPTIONS,
    ESTIMATE_NAMES,
    default_nd_model,
    truth_of,
)
from vke_jax.evaluation.metrics import rmse, window_mask
from vke_jax.filters.continuous import failure_message, run_continuous_filter
from vke_jax.filters.ekf import run_filter
from vke_jax.filters.models.linear_stochastic import LinearStochasticModel, ls_initial_state
from vke_jax.filters.models.nonlinear_deterministic import nd_initial_state
from vke_jax.workflows.reproduction import THESIS_OFFSETS

MAX_STEPS = 200_000


def problem(traj, name):
    """(model, signals(z), prior(e), discrete options) of the LS or ND filter."""
    if name == "ls":
        model = LinearStochasticModel()

        def prior(e):
            return ls_initial_state(e, vx0=traj.states[0, 0], omega_f0=traj.states[0, 3],
                                    omega_r0=traj.states[0, 4], Rw=model.vehicle.Rw)  # fmt: skip

        def signals(z):
            return model.signals(traj.inputs[:, 0], traj.inputs[:, 1], z)

        return model, signals, prior, None
    model = default_nd_model()

    def prior(e):
        return nd_initial_state(e, vx0=traj.states[0, 0], suspension_P0=CONTINUOUS_ND_SUSPENSION_P0)

    def signals(z):
        return model.signals(traj.inputs[:, 0], None, z)

    return model, signals, prior, DEFAULT_ND_OPTIONS


def make_runner(traj, name, mode, **kw):
    model, signals, prior, options = problem(traj, name)

    def run(e, key):
        u, y = signals(vke.sample_sensors(traj, key=key))
        x0, P0 = prior(e)
        if mode == "default":
            return run_filter(model, x0, P0, traj.ts, u, y, options=options), None
        return run_continuous_filter(model, x0, P0, traj.ts, u, y, max_steps=MAX_STEPS, **kw)

    return run


def timing(traj, repeats):
    print("\n1. per-run time [s], e = 0.1 (compile apart; run = best of repeats)")
    print(f"{'filter':6} {'mode':10} {'B':>3} {'compile':>8} {'run':>8} {'per run':>8} "
          f"{'vs default':>10} {'max steps':>9}")  # fmt: skip
    for name in ("ls", "nd"):
        for B in (1, 8):
            keys = jax.vmap(jax.random.key)(jnp.arange(B))
            base = None
            for mode in ("default", "continuous"):
                run = make_runner(traj, name, mode)
                fn = jax.jit(jax.vmap(lambda k, run=run: run(jnp.asarray(0.1), k)))
                start = time.perf_counter()
                compiled = fn.lower(keys).compile()
                compile_s = time.perf_counter() - start
                best = np.inf
                for _ in range(repeats):
                    start = time.perf_counter()
                    out = jax.block_until_ready(compiled(keys))
                    best = min(best, time.perf_counter() - start)
                per = best / B
                base = per if mode == "default" else base
                steps = "" if out[1] is None else str(int(np.max(out[1].num_steps)))
                print(f"{name:6} {mode:10} {B:3d} {compile_s:8.2f} {best:8.3f} {per:8.3f} "
                      f"{per / base:10.2f} {steps:>9}")  # fmt: skip


def table3(traj):
    print("\n2. Table-3-like step statistics, seed 0, e = 0.1 (thesis ode45 at 8e-4: "
          "LS min 5.02e-13 mean 6.66e-5; ND min 1.91e-18 mean 3.20e-5)")  # fmt: skip
    print(f"{'filter':6} {'form':12} {'tol':>7} {'accepted':>8} {'rejected':>8} "
          f"{'min step':>10} {'mean step':>10}  outcome")  # fmt: skip
    key = jax.random.key(0)
    for name in ("ls", "nd"):
        for form in ("information", "covariance"):
            for tol in (8e-4, 1e-6, 1e-8):
                run = make_runner(traj, name, "continuous", rtol=tol, atol=tol, form=form)
                result, s = jax.block_until_ready(jax.jit(run)(jnp.asarray(0.1), key))
                if not bool(s.success):
                    outcome = "FAILED: " + failure_message(int(s.result)).split(".")[0]
                elif bool(result.diverged):
                    outcome = f"diverged at sample {int(result.diverged_index)}"
                else:
                    outcome = "ok"
                print(f"{name:6} {form:12} {tol:7.0e} {int(s.num_accepted):8d} "
                      f"{int(s.num_rejected):8d} {float(s.min_step):10.3e} "
                      f"{float(s.mean_step):10.3e}  {outcome}")  # fmt: skip


def errors(traj, seeds):
    print(f"\n3. RMSE over [0.5, 3] s, mean over {seeds} seeds (diverged runs excluded; "
          "'div' = how many)")  # fmt: skip
    truth = truth_of(traj)
    mask = window_mask(traj.ts, (0.5, 3.0))
    e = jnp.asarray(THESIS_OFFSETS, float)
    keys = jax.vmap(jax.random.key)(jnp.arange(seeds))
    print(
        f"{'filter':6} {'mode':10} {'e':>4} {'div':>3} "
        + " ".join(f"{q:>8}" for q in ESTIMATE_NAMES)
    )
    for name in ("ls", "nd"):
        for mode in ("default", "continuous"):
            run = make_runner(traj, name, mode)

            def one(e, k, run=run):
                result, _ = run(e, k)
                return rmse(result.outputs[:, :7], truth, mask), result.diverged

            err, div = jax.jit(jax.vmap(jax.vmap(one, (None, 0)), (0, None)))(e, keys)
            err, div = np.asarray(err), np.asarray(div)
            for i, ei in enumerate(THESIS_OFFSETS):
                ok = ~div[i]
                vals = err[i][ok].mean(axis=0) if ok.any() else np.full(7, np.nan)
                print(
                    f"{name:6} {mode:10} {ei:4.1f} {int((~ok).sum()):3d} "
                    + " ".join(f"{v:8.4g}" for v in vals)
                )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--skip-errors", action="store_true")
    args = parser.parse_args()
    traj = vke.simulate(vke.VehicleParams(), vke.BurckhardtParams(), vke.ThesisManeuver())
    print(f"device: {jax.devices()[0]}, thesis manoeuvre, {traj.ts.shape[0]} samples")
    timing(traj, args.repeats)
    table3(traj)
    if not args.skip_errors:
        errors(traj, args.seeds)


if __name__ == "__main__":
    main()
