"""Benchmark compile time (cold and with JAX's persistent cache) and time against run length.

Part 1, compile (issue 4 targets: cold compile < 10 s, warm start < 2 s with the persistent
cache). Every measurement runs in a fresh subprocess, so JAX's in-memory caches are empty:

- `nd`: the ND filter program of `bench_filters.py` (default ND model and options, sensor
  noise for B seeds, vmapped, thesis trajectory baked in as a constant); the thesis
  simulation it needs is timed apart (its own compile + run);
- `pipeline`: `monte_carlo(..., estimators=("ls", "nd"))` on B runs, one chunk: simulation,
  sensors, LS and ND filters and the metrics in one executable (what `vke montecarlo`
  compiles); its compile time is `MonteCarloResult.compile_s` (trace + lower + compile).

Each program is measured three times: `cold` (no persistent cache), `populate` (a fresh,
empty cache directory: compiles and writes the cache) and `warm` (a new process on the
populated directory), with `vke_jax.enable_compilation_cache(tmpdir, min_compile_time_s=0)`
(`jax_compilation_cache_dir`, `jax_persistent_cache_min_compile_time_secs = 0`,
`jax_persistent_cache_min_entry_size_bytes = -1`) set before anything compiles. The
process start (interpreter launch until the first line of the script) and `import jax,
vke_jax` are reported apart from the compile. Tracing and
lowering are not cached by the persistent cache (its key is the lowered program), so a warm
start still pays them; "warm start" below is trace + lower + cache load + first run, import
excluded (the import is also printed).

Part 2, run length (target: time for 2T <= 2.1x time for T). In this process: LS and ND
filter programs (vmapped over B seeds) on the thesis manoeuvre at 1 kHz for T = 3 s (3001
samples) and 2T = 6 s (6001 samples): compile time of each, then run times measured in
interleaved rounds (T, 2T, T, 2T, ...: a change of the machine's load hits both alike),
best of the rounds, and the 2T/T ratios.

Equinox's `error_if` (behind diffrax's `throw=True` in `simulate`) compiles to a host
callback, and JAX never writes an executable with host callbacks to the persistent cache:
the script prints, per row, which modules were not written and why. `--eqx-on-error nan`
sets `EQX_ON_ERROR=nan` in the subprocesses (errors become NaNs instead of callbacks) to
measure what the cache would give without them.

Run:  python benchmarks/bench_compile.py [--batch 16] [--repeats 7] [--skip-compile]
      [--skip-length] [--programs nd pipeline] [--eqx-on-error nan]
"""

import time

_T_SCRIPT = time.time()  # before the heavy imports: the process-start measurement

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402

COLD_TARGET_S = 10.0
WARM_TARGET_S = 2.0
LENGTH_TARGET = 2.1


def _count_files(path):
    if not path or not os.path.isdir(path):
        return 0
    return sum(len(files) for _, _, files in os.walk(path))


class _Collect(logging.Handler):
    """Keeps the persistent-cache messages of `jax._src.compiler` (logged at DEBUG)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.hits, self.misses, self.unwritten = [], [], []

    def emit(self, record):
        message = record.getMessage()
        name = message.split("'")[1] if "'" in message else message
        if message.startswith("Persistent compilation cache hit"):
            self.hits.append(name)
        elif message.startswith("PERSISTENT COMPILATION CACHE MISS"):
            self.misses.append(name)
        elif message.startswith("Not writing persistent cache entry"):
            self.unwritten.append(f"{name} ({message.split(' because ')[-1][:32]})")


def child(program: str, cache: str | None, launched: float, batch: int) -> dict:
    """One measurement in this (fresh) process; returns a JSON-able dict."""
    out = {"program": program, "process_start_s": _T_SCRIPT - launched}
    collect = _Collect()
    compiler_log = logging.getLogger("jax._src.compiler")
    compiler_log.addHandler(collect)
    compiler_log.setLevel(logging.DEBUG)
    start = time.perf_counter()
    import jax
    import jax.numpy as jnp
    import numpy as np

    import vke_jax as vke

    if cache:  # every program: no minimum compile time
        vke.enable_compilation_cache(cache, min_compile_time_s=0.0)

    out["import_s"] = time.perf_counter() - start
    out["cache_files_before"] = _count_files(cache)
    if program == "nd":
        from vke_jax.estimators import default_nd_model, run_nd

        start = time.perf_counter()
        traj = vke.simulate(vke.VehicleParams(), vke.BurckhardtParams(), vke.ThesisManeuver())
        jax.block_until_ready(traj.states)
        out["simulate_s"] = time.perf_counter() - start
        model = default_nd_model()

        def nd(key):
            run = run_nd(traj, vke.sample_sensors(traj, key=key), 0.1, model=model)
            return run.estimate, run.diverged

        keys = jax.vmap(jax.random.key)(jnp.arange(batch))
        start = time.perf_counter()
        lowered = jax.jit(jax.vmap(nd)).lower(keys)
        out["lower_s"] = time.perf_counter() - start
        start = time.perf_counter()
        compiled = lowered.compile()
        out["compile_s"] = time.perf_counter() - start
        start = time.perf_counter()
        _, diverged = jax.block_until_ready(compiled(keys))
        out["first_run_s"] = time.perf_counter() - start
        out["diverged"] = int(np.sum(diverged))
        # The filter program alone: trace + lower + compile, and that plus the first run.
        out["program_compile_s"] = out["lower_s"] + out["compile_s"]
        out["to_result_s"] = out["program_compile_s"] + out["first_run_s"]
    else:
        from vke_jax.workflows.montecarlo import monte_carlo

        e = np.linspace(0.0, 1.0, batch)
        start = time.perf_counter()
        result = monte_carlo(e, estimators=("ls", "nd"), chunk_size=batch, devices=1,
                             progress=False)  # fmt: skip
        out["call_s"] = time.perf_counter() - start
        out["program_compile_s"] = result.compile_s
        out["first_run_s"] = result.run_s
        out["to_result_s"] = out["call_s"]
        out["diverged"] = int(sum(int(run.diverged.sum()) for run in result.per_run.values()))
    out["cache_files_after"] = _count_files(cache)
    out["cache_hits"], out["cache_misses"] = len(collect.hits), len(collect.misses)
    out["not_written"] = collect.unwritten
    return out


def run_child(program: str, cache: str | None, batch: int, env: dict | None = None) -> dict:
    command = [sys.executable, os.path.abspath(__file__), "--child", program, "--batch",
               str(batch), "--cache", cache or "", "--launched"]  # fmt: skip
    launched = time.time()
    done = subprocess.run([*command, repr(launched)], capture_output=True, text=True,
                          env=None if env is None else {**os.environ, **env})  # fmt: skip
    wall = time.time() - launched
    if done.returncode != 0:
        raise RuntimeError(f"{program} ({cache}) failed:\n{done.stderr[-3000:]}")
    row = json.loads(done.stdout.strip().splitlines()[-1])
    row["process_wall_s"] = wall
    return row


def compile_part(batch: int, programs=("nd", "pipeline"), env: dict | None = None) -> None:
    print(f"Part 1: compile, fresh process per row, B = {batch}"
          + (f", environment {env}" if env else "") + "\n", flush=True)  # fmt: skip
    header = (f"{'program':<10}{'mode':<10}{'start [s]':>10}{'import [s]':>11}{'sim [s]':>9}"
              f"{'compile [s]':>12}{'1st run [s]':>12}{'to result [s]':>14}"
              f"{'process [s]':>12}{'cache files':>13}{'hits/misses':>13}")  # fmt: skip
    print(header + "\n" + "-" * len(header), flush=True)
    results = {}
    for program in programs:
        with tempfile.TemporaryDirectory(prefix=f"jaxcache_{program}_") as tmp:
            for mode, cache in (("cold", None), ("populate", tmp), ("warm", tmp)):
                r = run_child(program, cache, batch, env)
                results[program, mode] = r
                sim = f"{r['simulate_s']:>9.2f}" if "simulate_s" in r else f"{'-':>9}"
                print(f"{program:<10}{mode:<10}{r['process_start_s']:>10.2f}{r['import_s']:>11.2f}"
                      f"{sim}{r['program_compile_s']:>12.2f}{r['first_run_s']:>12.3f}"
                      f"{r['to_result_s']:>14.2f}{r['process_wall_s']:>12.2f}"
                      f"{r['cache_files_after']:>13d}"
                      f"{str(r['cache_hits']) + '/' + str(r['cache_misses']):>13}",
                      flush=True)  # fmt: skip
    print("\ncompile = trace + lower + XLA compile (or persistent-cache load) of the program;")
    print("nd: 'sim' is the thesis simulation (its own compile + run), outside 'compile';")
    print("to result = compile + first run (nd) or the whole monte_carlo call (pipeline),")
    print("import excluded; process = launch to exit, as seen by the parent; hits/misses:")
    print("persistent-cache look-ups of this process (jax._src.compiler's log).\n")
    if "nd" in programs:
        nd_cold, nd_warm = results["nd", "cold"], results["nd", "warm"]
        print(f"nd filter program: trace + lower {nd_cold['lower_s']:.2f} s cold, "
              f"{nd_warm['lower_s']:.2f} s warm; XLA compile {nd_cold['compile_s']:.2f} s "
              f"cold, cache load {nd_warm['compile_s']:.2f} s warm")  # fmt: skip
    for (program, mode), r in results.items():
        # Only the reasons other than the (default, cold-run) 1 s minimum compile time.
        reasons = sorted({w for w in r["not_written"] if "seconds to compile" not in w})
        if mode != "cold" and reasons:
            print(f"{program} {mode}: not written to the cache: " + "; ".join(reasons))
    print()
    for program in programs:
        cold = results[program, "cold"]["program_compile_s"]
        warm = results[program, "warm"]
        warm_s = warm["to_result_s"] + (warm.get("simulate_s", 0.0))
        print(f"{program}: cold compile {cold:.1f} s vs target < {COLD_TARGET_S:.0f} s: "
              f"{'met' if cold < COLD_TARGET_S else 'MISSED'}; warm start (cached compile "
              f"{warm['program_compile_s']:.2f} s, + first run"
              f"{' + simulation' if 'simulate_s' in warm else ''} = {warm_s:.2f} s, + import "
              f"{warm_s + warm['import_s']:.2f} s) vs target < {WARM_TARGET_S:.0f} s: "
              f"{'met' if warm_s < WARM_TARGET_S else 'MISSED'}", flush=True)  # fmt: skip
    print()


def length_part(batch: int, repeats: int) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import vke_jax as vke
    from vke_jax.estimators import default_nd_model, run_ls, run_nd
    from vke_jax.filters.models.linear_stochastic import LinearStochasticModel

    print(f"Part 2: run length, this process, B = {batch}; all four programs compiled first, "
          f"then timed in {repeats} interleaved rounds (T, 2T, T, 2T, ...), best of each\n",
          flush=True)  # fmt: skip
    ls_model, nd_model = LinearStochasticModel(), default_nd_model()
    keys = jax.vmap(jax.random.key)(jnp.arange(batch))
    compiled, compile_s, samples = {}, {}, {}
    for duration in (3.0, 6.0):
        traj = vke.simulate(vke.VehicleParams(), vke.BurckhardtParams(), vke.ThesisManeuver(),
                            duration=duration)  # fmt: skip
        samples[duration] = int(traj.ts.shape[0])

        def ls(key, traj=traj):
            run = run_ls(traj, vke.sample_sensors(traj, key=key), 0.1, model=ls_model)
            return run.estimate, run.diverged

        def nd(key, traj=traj):
            run = run_nd(traj, vke.sample_sensors(traj, key=key), 0.1, model=nd_model)
            return run.estimate, run.diverged

        for name, fn in (("ls", ls), ("nd", nd)):
            start = time.perf_counter()
            compiled[name, duration] = jax.jit(jax.vmap(fn)).lower(keys).compile()
            compile_s[name, duration] = time.perf_counter() - start
    best = {k: np.inf for k in compiled}
    diverged = {}
    for k, program in compiled.items():  # warm-up call, not timed
        diverged[k] = int(np.sum(jax.block_until_ready(program(keys))[1]))
    for _ in range(repeats):
        for name in ("ls", "nd"):
            for duration in (3.0, 6.0):
                start = time.perf_counter()
                jax.block_until_ready(compiled[name, duration](keys))
                best[name, duration] = min(best[name, duration], time.perf_counter() - start)
    header = (f"{'filter':<8}{'duration [s]':>13}{'T':>7}{'compile [s]':>13}{'run [s]':>10}"
              f"{'per sample [us]':>17}{'diverged':>10}")  # fmt: skip
    print(header + "\n" + "-" * len(header), flush=True)
    for name in ("ls", "nd"):
        for duration in (3.0, 6.0):
            k, T = (name, duration), samples[duration]
            print(f"{name:<8}{duration:>13.1f}{T:>7d}{compile_s[k]:>13.2f}{best[k]:>10.3f}"
                  f"{1e6 * best[k] / (T * batch):>17.2f}{diverged[k]:>10d}")  # fmt: skip
    print()
    for name in ("ls", "nd"):
        c1, c2 = compile_s[name, 3.0], compile_s[name, 6.0]
        r1, r2 = best[name, 3.0], best[name, 6.0]
        print(f"{name}: run time 2T/T = {r2 / r1:.2f}x (target <= {LENGTH_TARGET}x: "
              f"{'met' if r2 / r1 <= LENGTH_TARGET else 'MISSED'}); compile time 2T/T = "
              f"{c2 / c1:.2f}x", flush=True)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=16, help="runs per program (16)")
    parser.add_argument("--repeats", type=int, default=7, help="timing rounds, best of (7)")
    parser.add_argument("--skip-compile", action="store_true", help="skip part 1")
    parser.add_argument("--skip-length", action="store_true", help="skip part 2")
    parser.add_argument("--programs", nargs="+", choices=("nd", "pipeline"),
                        default=["nd", "pipeline"], help="part 1's programs (both)")  # fmt: skip
    parser.add_argument("--eqx-on-error", choices=("raise", "nan", "breakpoint"), default=None,
                        help="set EQX_ON_ERROR in part 1's subprocesses (unset)")  # fmt: skip
    parser.add_argument("--child", choices=("nd", "pipeline"), help=argparse.SUPPRESS)
    parser.add_argument("--cache", default="", help=argparse.SUPPRESS)
    parser.add_argument("--launched", type=float, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        launched = _T_SCRIPT if args.launched is None else args.launched
        print(json.dumps(child(args.child, args.cache or None, launched, args.batch)))
        return
    import jax

    print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({os.cpu_count()} CPUs), "
          "float64; thesis manoeuvre at 1 kHz, e = 0.1 (nd) / e in [0, 1] (pipeline)\n",
          flush=True)  # fmt: skip
    if not args.skip_compile:
        env = None if args.eqx_on_error is None else {"EQX_ON_ERROR": args.eqx_on_error}
        compile_part(args.batch, tuple(args.programs), env)
    if not args.skip_length:
        length_part(args.batch, args.repeats)


if __name__ == "__main__":
    main()
