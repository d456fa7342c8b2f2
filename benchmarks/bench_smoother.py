"""Benchmark the RTS smoother against the filter alone on the same record (issue 18).

On the thesis manoeuvre (1 kHz) with one sensor record per seed, for each estimator (`nd`,
`ls`): compile and per-run time of the filter alone (`run_filter`, diagonal covariances,
what `vke estimate` runs) and of filter + smoother (`smooth`, one pass and the checkpointed
form with `--chunk`), each vmapped over a batch of B seeds, best of `--repeats` calls with
`block_until_ready`, the programs interleaved
within each round. The ratio smoother / filter is the number to read (target <= 2x).

`--long N` also smooths a synthetic N-row log (the record repeated end to end) through
`vke_jax.estimate(..., smooth=True)`'s chunked host loop and prints the peak RSS of the
process (`resource.getrusage`), which must stay bounded (target <= 2 GiB at N = 10^6).

Run:  python benchmarks/bench_smoother.py [--duration 3] [--batch 16] [--repeats 3]
      [--estimators nd ls] [--chunk 500] [--long 1000000]
"""

import argparse
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

import vke_jax as vk
from vke_jax.estimators import record_signals
from vke_jax.filters.ekf import run_filter
from vke_jax.filters.smoother import smooth

E = 0.1


def compiled(fn, args):
    start = time.perf_counter()
    program = jax.jit(fn).lower(*args).compile()
    return program, time.perf_counter() - start


def interleaved(programs, args, repeats):
    """Best time of each program over `repeats` rounds, the programs alternating within a
    round (a shared machine's load then hits them alike)."""
    best = [np.inf] * len(programs)
    for _ in range(repeats):
        for i, program in enumerate(programs):
            start = time.perf_counter()
            jax.block_until_ready(program(*args))
            best[i] = min(best[i], time.perf_counter() - start)
    return best


def programs(est, traj, chunk):
    x0, P0 = est.offset_prior(E, traj)

    def signals(key):
        z = vk.sample_sensors(traj, key=key)
        return est.select_signals(record_signals(traj, z))

    def filt(key):
        us, zs = signals(key)
        r = run_filter(est.model, x0, P0, traj.ts, us, zs, options=est.options)
        return r.outputs, r.outputs_std

    def smoothed(key, chunk_size=None):
        us, zs = signals(key)
        r = smooth(est.model, x0, P0, traj.ts, us, zs, options=est.options,
                   chunk_size=chunk_size).smoothed  # fmt: skip
        return r.outputs, r.outputs_std

    out = {"filter": filt, "filter + smoother": smoothed}
    if chunk:
        out[f"filter + smoother, chunks of {chunk}"] = lambda key: smoothed(key, chunk)
    return out


def long_log(est_name, rows, traj, chunk):
    z = np.asarray(vk.sample_sensors(traj, key=jax.random.key(0)))
    signals = {k: np.asarray(v) for k, v in record_signals(traj, z).items()}
    T = len(traj.ts)
    reps = -(-rows // T)
    dt = float(traj.ts[1] - traj.ts[0])
    log = {"t": dt * np.arange(reps * T)[:rows]}
    for k, v in signals.items():
        log[k] = np.tile(v, reps)[:rows]
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    start = time.perf_counter()
    out = vk.estimate(log, estimator=est_name, chunk_size=chunk, smooth=True)
    wall = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"long log: {rows} rows, {est_name} smoothed in chunks of {chunk}: {wall:.1f} s "
          f"({rows / wall:.0f} rows/s), diverged row {out.diverged_row}; peak RSS "
          f"{peak:.2f} GiB (before the log: {before:.2f} GiB)")  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--estimators", nargs="+", default=["nd", "ls"])
    ap.add_argument("--chunk", type=int, default=0, help="also time chunk_size=CHUNK")
    ap.add_argument("--long", type=int, default=0, help="rows of a long log to smooth")
    ap.add_argument("--long-chunk", type=int, default=20_000)
    args = ap.parse_args()
    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
                       rate=args.rate, duration=args.duration)  # fmt: skip
    keys = jax.vmap(jax.random.key)(jnp.arange(args.batch))
    print(f"{len(traj.ts)} samples, B = {args.batch}, device {jax.devices()[0].platform}")
    print("| estimator | program | compile [s] | per run [ms] | vs filter |")
    print("|---|---|---|---|---|")
    for name in args.estimators:
        est = vk.get_estimator(name)
        built = {label: compiled(jax.vmap(fn), (keys,))
                 for label, fn in programs(est, traj, args.chunk).items()}  # fmt: skip
        runs = interleaved([p for p, _ in built.values()], (keys,), args.repeats)
        base = 1e3 * runs[0] / args.batch
        for (label, (_, c)), run in zip(built.items(), runs, strict=True):
            per_run = 1e3 * run / args.batch
            print(f"| {name} | {label} | {c:.1f} | {per_run:.2f} | {per_run / base:.2f}x |")
    if args.long:
        long_log(args.estimators[0], args.long, traj, args.long_chunk)


if __name__ == "__main__":
    main()
