"""Benchmark `vke estimate` on a long log: rows/s of the streamed, chunked CSV path.

Simulates the thesis manoeuvre followed by cruising for `--rows` samples at 1 kHz, writes the
noisy log CSV (not timed), then runs `vke_jax.workflows.logs.estimate_csv` twice with the ND filter:
the first run includes compiling the filter program (one: `logs.PIECE`-sample pieces, the
last padded), the second is warm. Each run is a validation pass over the file plus a
filter-write pass, `--chunk` rows at a time (the file is read again only past
`logs.HOLD_ROWS` rows); the peak resident memory (ru_maxrss) shows that memory does not grow
with the log beyond that.

Run:  python benchmarks/bench_logs.py [--rows 200000] [--chunk 20000] [--filter nd]
      (--rows 1000000 for the million-row log)
"""

import argparse
import os
import resource
import tempfile
import time

import jax
import numpy as np

import vke_jax as vke
from vke_jax.estimators import estimator_names
from vke_jax.io import write_csv
from vke_jax.workflows.logs import estimate_csv


def make_log(path: str, rows: int) -> None:
    traj = vke.simulate(
        vke.VehicleParams(),
        vke.BurckhardtParams(),
        vke.ThesisManeuver(),
        ts=np.arange(rows) * 1e-3,
        max_steps=1 << 20,
        record_steps=False,
    )
    z = np.asarray(vke.sample_sensors(traj, key=jax.random.key(0)))
    table = np.column_stack([np.asarray(traj.ts), np.asarray(traj.inputs), z])
    write_csv(path, ["t", "delta", "Tb", "r", "omega_f", "omega_r", "ax", "ay"], table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=200_000)
    parser.add_argument("--chunk", type=int, default=20_000)
    parser.add_argument("--filter", choices=estimator_names(), default="nd")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log, out = os.path.join(tmp, "log.csv"), os.path.join(tmp, "est.csv")
        start = time.perf_counter()
        make_log(log, args.rows)
        size = os.path.getsize(log) / 2**20
        print(
            f"log: {args.rows} rows, {size:.0f} MiB, made in {time.perf_counter() - start:.1f} s"
            f" ({jax.devices()[0].platform}, chunk {args.chunk}, filter {args.filter})"
        )
        for label in ("cold (with compile)", "warm"):
            start = time.perf_counter()
            info = estimate_csv(log, out, estimator=args.filter, chunk_size=args.chunk)
            wall = time.perf_counter() - start
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(f"{label:>20}: {wall:7.1f} s, {info.rows / wall:9.0f} rows/s, "
                  f"diverged at {info.diverged_row}, peak RSS {rss:.0f} MiB")  # fmt: skip


if __name__ == "__main__":
    main()
