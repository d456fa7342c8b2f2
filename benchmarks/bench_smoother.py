"""Benchmark the RTS smoother against the filter alone on the same record (issue 18).

On the thesis manoeuvre (1 kHz) with one sensor record per seed, for each estimator (`nd`,
`ls`): compile and per-run time of the filter alone (`run_filter`, diagonal covariances,
what `vke estimate` runs) and of filter + smoother (`smooth`, one pass and the checkpointed
form with `--chunk`), each vmapped over a batch of B seeds, best of `--repeats` calls with
`block_until_ready`, the programs interleaved
within each round. The ratio smoother / filter is the number to read (target <= 2x); on a
shared machine the process's CPU time (also printed) is the steadier one.

`--long N` also smooths a synthetic N-row log (a 10 s sine-with-dwell record repeated end
to end) through
`vke_jax.estimate(..., smooth=True)`'s chunked host loop and prints the peak RSS of the
process (`resource.getrusage`), which must stay bounded (target <= 2 GiB at N = 10^6);
`--long-compare` then also times `vke_jax.estimate` without smoothing on the same log, the
two alternating over `--repeats` - 1 rounds after compiling (the log path's forward pass is
the filter itself, which also writes its moments to a temporary file; the extra cost is
that and the backward pass).

Run:  python benchmarks/bench_smoother.py [--duration 3] [--batch 16] [--repeats 3]
      [--estimators nd ls] [--chunk 500] [--long 1000000 [--long-compare]]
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


def cpu_seconds():
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def interleaved(programs, args, repeats):
    """Best wall and best CPU time of each program over `repeats` rounds, the programs
    alternating within a round (a shared machine's load then hits them alike; the CPU time
    of the process is the steadier measure there)."""
    best, best_cpu = [np.inf] * len(programs), [np.inf] * len(programs)
    for _ in range(repeats):
        for i, program in enumerate(programs):
            start, cpu = time.perf_counter(), cpu_seconds()
            jax.block_until_ready(program(*args))
            best[i] = min(best[i], time.perf_counter() - start)
            best_cpu[i] = min(best_cpu[i], cpu_seconds() - cpu)
    return best, best_cpu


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


def long_log(est_name, rows, rate, chunk, compare, repeats):
    # A 10 s sine-with-dwell record repeated end to end: it starts and ends driving straight
    # at about the same speed, so the seams are small steps the filter rides through (the
    # thesis manoeuvre ends 5 m/s slower than it starts, and the filter diverges at a seam).
    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.SineWithDwell(),
                       rate=rate, duration=10.0)  # fmt: skip
    z = np.asarray(vk.sample_sensors(traj, key=jax.random.key(0)))
    signals = {k: np.asarray(v) for k, v in record_signals(traj, z).items()}
    T = len(traj.ts)
    reps = -(-rows // T)
    dt = float(traj.ts[1] - traj.ts[0])
    log = {"t": dt * np.arange(reps * T)[:rows]}
    for k, v in signals.items():
        log[k] = np.tile(v, reps)[:rows]
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20

    def run(smoothing):
        start, cpu = time.perf_counter(), cpu_seconds()
        out = vk.estimate(log, estimator=est_name, chunk_size=chunk, smooth=smoothing)
        return out, time.perf_counter() - start, cpu_seconds() - cpu

    out, wall, cpu = run(True)  # compiles (the smoother's programs hold the filter's)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    if compare:
        # After compiling, the two alternating (a shared machine's load hits them alike).
        best = {True: [np.inf, np.inf], False: [np.inf, np.inf]}
        for _ in range(max(repeats - 1, 1)):
            for smoothing in (True, False):
                _, w, c = run(smoothing)
                best[smoothing] = [min(best[smoothing][0], w), min(best[smoothing][1], c)]
        (wall, cpu), (filter_wall, filter_cpu) = best[True], best[False]
    print(f"long log: {rows} rows, {est_name} smoothed in chunks of {chunk}: {wall:.1f} s "
          f"({rows / wall:.0f} rows/s, CPU {cpu:.1f} s), diverged row {out.diverged_row}; "
          f"peak RSS {peak:.2f} GiB (before the log: {before:.2f} GiB)")  # fmt: skip
    if compare:
        print(f"long log: the filter alone {filter_wall:.1f} s (CPU {filter_cpu:.1f} s); "
              f"smoothed / filter {wall / filter_wall:.2f}x wall, {cpu / filter_cpu:.2f}x "
              "CPU")  # fmt: skip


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
    ap.add_argument("--long-compare", action="store_true",
                    help="also time the filter alone on the long log (after the smoother, so "
                         "the peak RSS is the smoother's)")  # fmt: skip
    args = ap.parse_args()
    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
                       rate=args.rate, duration=args.duration)  # fmt: skip
    keys = jax.vmap(jax.random.key)(jnp.arange(args.batch))
    print(f"{len(traj.ts)} samples, B = {args.batch}, device {jax.devices()[0].platform}")
    print("| estimator | program | compile [s] | per run [ms] | vs filter | CPU per run [ms] | "
          "CPU vs filter |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for name in args.estimators:
        est = vk.get_estimator(name)
        built = {label: compiled(jax.vmap(fn), (keys,))
                 for label, fn in programs(est, traj, args.chunk).items()}  # fmt: skip
        runs, cpus = interleaved([p for p, _ in built.values()], (keys,), args.repeats)
        for (label, (_, c)), run, cpu in zip(built.items(), runs, cpus, strict=True):
            per_run, cpu_run = 1e3 * run / args.batch, 1e3 * cpu / args.batch
            print(f"| {name} | {label} | {c:.1f} | {per_run:.2f} | {run / runs[0]:.2f}x | "
                  f"{cpu_run:.2f} | {cpu / cpus[0]:.2f}x |")  # fmt: skip
    if args.long:
        long_log(args.estimators[0], args.long, args.rate, args.long_chunk, args.long_compare,
                 args.repeats)  # fmt: skip


if __name__ == "__main__":
    main()
