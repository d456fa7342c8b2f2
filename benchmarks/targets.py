"""The six speed targets of the speed issue, each measured and printed with its ratio.

Every number is measured in this run (ratios against a baseline timed in the same run, never
figures copied from elsewhere); the last lines are a summary with the command and the date.
The `vke` commands run in fresh processes with a fresh persistent-cache folder (cold), then
again on the filled folder (warm), as a user would run them.

1. Full pipeline: `vke montecarlo --runs B --estimators ls,nd` (the default device choice)
   runs/s against the NumPy/SciPy implementation's seconds per run (`numpy_baseline.py`,
   timed here): >= 200x; the ND-only pipeline against the baseline's plant + ND: >= 300x.
2. Logs: `vke estimate --filter nd|ls` on a `--rows` 1 kHz log (`bench_logs.make_log`):
   >= 30,000 rows/s including compile (cold and warm cache; the CLI's own rows/s, which
   excludes the interpreter start and `import vke_jax`, and the process wall beside it);
   the filter program compiled once per configuration: a second log of another length is a
   persistent-cache hit of `jit__run_chunk`.
3. Compile: `vke reproduce` <= 20 s wall cold, <= 8 s warm (and which programs the warm run
   still had to compile); the ND filter program <= 8 s cold (`bench_compile.py`'s `nd`
   child); the ND gradient program <= 25 s (target 4's compile).
4. Gradients: value_and_grad / forward <= 4x for LS and ND at B within 1 GiB
   (`bench_fitting.measure`, checkpointed).
5. Test suite <= 6 min: only with `--suite` (runs `pytest -m "not slow"`; never on a busy
   shared box).
6. Growth: the ND pipeline's time for 2T (6 s) <= 2.1x T (3 s), and for 4B <= 4.2x B
   (`vke montecarlo`, run time without compile; T and 2T in `--growth-rounds`
   interleaved rounds, the best of each).

Run:  python benchmarks/targets.py            (full sizes: a quiet machine, tens of minutes)
      python benchmarks/targets.py --small    (B = 32, a 20,001-row log, reproduce with
                                               --seeds 1: a few minutes)
      python benchmarks/targets.py --only 2 3 (some targets)
"""

import argparse
import datetime
import json
import os
import re
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

# Runs `vke` in a fresh process and reports the persistent cache's hits, misses and the
# programs it could not write because they hold host callbacks.
VKE = """
import json, sys
from vke_jax.compilation_cache import watch_cache_events
seen = watch_cache_events()
from vke_jax.cli import main
rc = main(sys.argv[1:])
print("CACHE " + json.dumps({"rc": rc, **seen}))
"""


def vke(args, cache):
    """Run `vke ARGS` in a new process on the cache folder: (stdout, cache record, wall s)."""
    env = {k: v for k, v in os.environ.items() if k != "VKE_JAX_NO_CACHE"}
    env["VKE_JAX_CACHE_DIR"] = cache
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", VKE, *args], env=env, capture_output=True,
                          text=True)  # fmt: skip
    wall = time.perf_counter() - start
    if done.returncode != 0 and "CACHE " not in done.stdout:
        raise RuntimeError(f"vke {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    line = [t for t in done.stdout.splitlines() if t.startswith("CACHE ")][-1]
    return done.stdout, json.loads(line[len("CACHE ") :]), wall


def verdict(value, target, *, at_most):
    ok = value <= target if at_most else value >= target
    return "met" if ok else "MISSED"


def montecarlo(tmp, cache, runs, estimators, duration=3.0):
    out = os.path.join(tmp, f"mc_{estimators}_{runs}_{duration}".replace(",", "_"))
    vke(["montecarlo", "--runs", str(runs), "--estimators", estimators, "--duration",
         str(duration), "--keep", "0", "--no-figures", "--no-progress", "--out", out],
        cache)  # fmt: skip
    with open(os.path.join(out, "metrics.json")) as handle:
        return json.load(handle)


def target1(args, tmp, summary):
    import numpy_baseline

    base = numpy_baseline.run_pipeline()["times"]
    per_run = sum(base.values())
    plant_nd = base["plant"] + base["ND"]
    print(f"  NumPy/SciPy baseline: {per_run:.2f} s per run (plant {base['plant']:.2f}, "
          f"LS {base['LS']:.2f}, ND {base['ND']:.2f})")  # fmt: skip
    cache = os.path.join(tmp, "cache1")
    for estimators, baseline, target in (("ls,nd", per_run, 200.0), ("nd", plant_nd, 300.0)):
        m = montecarlo(tmp, cache, args.runs, estimators)
        ratio = m["runs_per_s"] * baseline
        met = verdict(ratio, target, at_most=False)
        line = (f"{estimators} pipeline, B = {m['runs']}, {m['devices']} device(s): "
                f"{m['runs_per_s']:.1f} runs/s (compile {m['compile_s']:.1f} s) = {ratio:.0f}x "
                f"the baseline (target >= {target:.0f}x: {met})")  # fmt: skip
        print("  " + line)
        summary.append(("1", line))


def target2(args, tmp, summary):
    from bench_logs import make_log

    rows2 = max(args.log_rows * 5 // 12, 3000)  # another length
    logs = {}
    for rows in (args.log_rows, rows2):
        logs[rows] = os.path.join(tmp, f"log{rows}.csv")
        make_log(logs[rows], rows)
    for name in ("nd", "ls"):
        cache = os.path.join(tmp, f"cache2_{name}")
        results = []
        for label, rows in (("cold", args.log_rows), ("warm", args.log_rows),
                            (f"other length ({rows2} rows), warm", rows2)):  # fmt: skip
            out = os.path.join(tmp, f"est_{name}.csv")
            stdout, seen, wall = vke(["estimate", "--log", logs[rows], "--filter", name,
                                      "--out", out], cache)  # fmt: skip
            rate = float(re.search(r"\((\d+) rows/s\)", stdout).group(1))
            hit = "jit__run_chunk" in seen["hit"]
            results.append((label, rate, rows / wall, hit))
            print(f"  {name} {label}: {rate:.0f} rows/s (CLI), {rows / wall:.0f} rows/s "
                  f"(process wall {wall:.1f} s), filter program "
                  f"{'loaded from the cache' if hit else 'compiled'}")  # fmt: skip
        (_, cold, cold_wall, _), (_, warm, warm_wall, _), (_, _, _, reused) = results
        line = (f"{name} on {args.log_rows} rows: {cold:.0f} rows/s cold, {warm:.0f} warm "
                f"(process wall: {cold_wall:.0f}, {warm_wall:.0f}) (target >= 30000: "
                f"{verdict(warm, 30000, at_most=False)} warm, "
                f"{verdict(cold, 30000, at_most=False)} cold); another length "
                f"{'reuses' if reused else 'RECOMPILES'} the program")  # fmt: skip
        summary.append(("2", line))


def target3(args, tmp, summary):
    import bench_compile

    cache = os.path.join(tmp, "cache3")
    walls = []
    for label in ("cold", "warm"):
        out = os.path.join(tmp, f"rep_{label}")
        _, seen, wall = vke(["reproduce", *args.reproduce_args, "--no-figures", "--out", out],
                            cache)  # fmt: skip
        walls.append(wall)
        # Most misses are tiny eager ops that are never written (< 1 s to compile).
        print(f"  vke reproduce {' '.join(args.reproduce_args)} {label}: {wall:.1f} s wall; "
              f"cache hits {sorted(set(seen['hit']))}, {len(seen['miss'])} misses; programs "
              f"with host callbacks (never cached): {sorted(set(seen['callbacks']))}")  # fmt: skip
    size = " ".join(args.reproduce_args) or "default size"
    summary.append(("3", f"vke reproduce ({size}): {walls[0]:.1f} s cold (target <= 20: "
                         f"{verdict(walls[0], 20, at_most=True)}), {walls[1]:.1f} s warm "
                         f"(target <= 8: {verdict(walls[1], 8, at_most=True)})"))  # fmt: skip
    nd = bench_compile.run_child("nd", None, args.batch)
    print(f"  ND filter program, B = {args.batch}, cold: trace + lower {nd['lower_s']:.1f} s, "
          f"compile {nd['compile_s']:.1f} s")  # fmt: skip
    cold = nd["program_compile_s"]
    summary.append(("3", f"ND filter program cold: {cold:.1f} s (target <= 8: "
                         f"{verdict(cold, 8, at_most=True)})"))  # fmt: skip


def target4(args, tmp, summary):
    import bench_fitting

    for name in ("ls", "nd"):
        r = bench_fitting.measure(name, args.grad_batch, True, 3)
        gib = max(r["forward_GiB"], r["grad_GiB"])
        ok = r["ratio"] <= 4.0 and gib <= 1.0
        line = (f"{name} value_and_grad / forward at B = {args.grad_batch}: {r['ratio']:.2f}x "
                f"in {r['grad_GiB']:.2f} GiB (target <= 4x within 1 GiB: "
                f"{'met' if ok else 'MISSED'}); gradient program compile "
                f"{r['grad_compile_s']:.1f} s")  # fmt: skip
        print("  " + line)
        summary.append(("4", line))
        if name == "nd":
            grad = r["grad_compile_s"]
            summary.append(("3", f"ND gradient program: {grad:.1f} s (target <= 25: "
                                 f"{verdict(grad, 25, at_most=True)})"))  # fmt: skip


def target5(args, tmp, summary):
    if not args.suite:
        summary.append(("5", "test suite: not run (pass --suite on a quiet machine)"))
        return
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", "not slow"],
                          cwd=os.path.dirname(HERE), capture_output=True, text=True)  # fmt: skip
    minutes = (time.perf_counter() - start) / 60
    tail = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else done.stderr[-200:]
    summary.append(("5", f"test suite: {minutes:.1f} min ({tail}) (target <= 6: "
                         f"{verdict(minutes, 6, at_most=True)})"))  # fmt: skip


def target6(args, tmp, summary):
    cache = os.path.join(tmp, "cache6")
    # T and 2T in interleaved rounds, the best of each: between two runs the box's speed
    # drifts by up to ~10%, as much as the margin of the 2.1x bound.
    runs = {3.0: [], 6.0: []}
    for _ in range(args.growth_rounds):
        for duration, times in runs.items():
            times.append(montecarlo(tmp, cache, args.runs, "nd", duration)["run_s"])
    t, t2 = min(runs[3.0]), min(runs[6.0])
    b4 = montecarlo(tmp, cache, 4 * args.runs, "nd", 3.0)["run_s"]
    rounds = ", ".join(f"{b / a:.2f}" for a, b in zip(runs[3.0], runs[6.0], strict=True))
    print(f"  ND pipeline run time: T {t:.1f} s, 2T {t2:.1f} s (best of {args.growth_rounds}; "
          f"2T / T per round: {rounds}), 4B {b4:.1f} s")  # fmt: skip
    for label, ratio, target in (("2T / T", t2 / t, 2.1), ("4B / B", b4 / t, 4.2)):
        line = (f"ND pipeline {label} (B = {args.runs}): {ratio:.2f}x (target <= {target}: "
                f"{verdict(ratio, target, at_most=True)})")  # fmt: skip
        print("  " + line)
        summary.append(("6", line))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true",
                        help="sizes for a busy 2-core box (a few minutes)")  # fmt: skip
    parser.add_argument("--only", nargs="+", choices=list("123456"), default=list("123456"))
    parser.add_argument("--runs", type=int, default=None, help="Monte-Carlo B (1024)")
    parser.add_argument("--log-rows", type=int, default=None, help="log rows (120001)")
    parser.add_argument("--batch", type=int, default=16, help="ND filter program B (16)")
    parser.add_argument("--grad-batch", type=int, default=None, help="gradient B (64)")
    parser.add_argument("--suite", action="store_true", help="also time the test suite")
    parser.add_argument("--growth-rounds", type=int, default=2,
                        help="interleaved rounds of T and 2T for target 6 (2)")  # fmt: skip
    args = parser.parse_args()
    small = args.small
    args.runs = args.runs or (32 if small else 1024)
    args.log_rows = args.log_rows or (20_001 if small else 120_001)
    args.grad_batch = args.grad_batch or (8 if small else 64)
    args.reproduce_args = ["--seeds", "1"] if small else []
    summary = []
    targets = {"1": target1, "2": target2, "3": target3, "4": target4, "5": target5,
               "6": target6}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for k in args.only:
            print(f"target {k}:", flush=True)
            start = time.perf_counter()
            targets[k](args, tmp, summary)
            print(f"  ({time.perf_counter() - start:.0f} s)", flush=True)
    import jax

    print(f"\nSummary: python benchmarks/targets.py {' '.join(sys.argv[1:])}".rstrip()
          + f"  ({datetime.datetime.now().isoformat(timespec='minutes')}, "
          f"{os.cpu_count()} CPUs, {jax.devices()[0].platform})")  # fmt: skip
    for k, line in sorted(summary, key=lambda kl: kl[0]):
        print(f"  {k}. {line}")


if __name__ == "__main__":
    main()
