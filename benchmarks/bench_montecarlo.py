"""Benchmark `monte_carlo`: compile time and throughput (runs/s) against the batch size.

For each batch size B the chunk is min(B, --max-chunk), so B = 1, 16, 128 each compile their
own executable (compile time reported) and B = 1024 reuses the 128-run one over 8 chunks.
Throughput is B / (time of the chunks after compiling), the simulation, sensors, filter and
metrics of every run included. With --devices 2 the same table is measured again on 2 CPU
devices in a subprocess (`jax_num_cpu_devices` must be set before JAX starts), and the
ratio of the two throughputs is printed: both are measured in this invocation, on this
machine. Peak memory is the process's resident high-water mark after each batch size.

Run:  python benchmarks/bench_montecarlo.py [--batches 1 16 128 1024] [--estimators nd]
      [--devices 2] [--max-chunk 128]
"""

import argparse
import json
import resource
import subprocess
import sys


def measure(batches, estimators, max_chunk, devices):
    """[(B, chunk, compile_s, run_s, runs_per_s)] on `devices` devices (this process)."""
    import jax

    if devices > 1:
        jax.config.update("jax_num_cpu_devices", devices)
    import numpy as np

    import vke_jax  # noqa: F401  (float64)
    from vke_jax.workflows.montecarlo import monte_carlo

    rows = []
    for B in batches:
        e = np.asarray(jax.random.uniform(jax.random.key(B), (B,)), float)
        chunk = min(B, max_chunk)
        chunk = -(-chunk // devices) * devices
        result = monte_carlo(e, estimators=estimators, chunk_size=chunk, devices=devices,
                             progress=False)  # fmt: skip
        if B <= 16:
            # Too short to time once: take the better of two passes.
            result2 = monte_carlo(e, estimators=estimators, chunk_size=chunk, devices=devices,
                                  progress=False)  # fmt: skip
            run_s = min(result.run_s, result2.run_s)
        else:
            run_s = result.run_s
        diverged = sum(int(run.diverged.sum()) for run in result.per_run.values())
        # The process's high-water mark so far (Linux: KiB): batches run in increasing size,
        # so a flat column means memory does not grow with the number of chunks.
        peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2.0**20
        rows.append({"B": B, "chunk": chunk, "compile_s": result.compile_s, "run_s": run_s,
                     "runs_per_s": B / run_s, "diverged": diverged,
                     "peak_rss_GiB": peak_gib})  # fmt: skip
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def table(rows, devices, baseline=None) -> str:
    lines = [f"devices = {devices}",
             "| B | chunk | compile [s] | run [s] | runs/s | vs 1 device | diverged "
             "| peak RSS [GiB] |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for i, r in enumerate(rows):
        ratio = "" if baseline is None else f"{r['runs_per_s'] / baseline[i]['runs_per_s']:.2f}x"
        lines.append(f"| {r['B']} | {r['chunk']} | {r['compile_s']:.1f} | {r['run_s']:.2f} | "
                     f"{r['runs_per_s']:.1f} | {ratio} | {r['diverged']} | "
                     f"{r['peak_rss_GiB']:.2f} |")  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 128, 1024])
    parser.add_argument("--estimators", default="nd", help="comma-separated (nd)")
    parser.add_argument("--max-chunk", type=int, default=128)
    parser.add_argument("--devices", type=int, default=2, help="also run on K CPU devices")
    parser.add_argument("--only", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    estimators = tuple(args.estimators.split(","))
    if args.only is not None:  # the subprocess: one device count, JSON on stdout
        print(json.dumps(measure(args.batches, estimators, args.max_chunk, args.only)))
        return
    one = measure(args.batches, estimators, args.max_chunk, 1)
    print(table(one, 1), flush=True)
    if args.devices > 1:
        command = [sys.executable, __file__, "--only", str(args.devices), "--estimators",
                   args.estimators, "--max-chunk", str(args.max_chunk), "--batches",
                   *map(str, args.batches)]  # fmt: skip
        done = subprocess.run(command, capture_output=True, text=True, check=True)
        print(table(json.loads(done.stdout), args.devices, baseline=one))


if __name__ == "__main__":
    main()
