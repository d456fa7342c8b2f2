"""Where `vke reproduce` spends its time, stage by stage, in one process.

The speed issue's target 3 (`vke reproduce` <= 20 s cold, <= 8 s warm) is paced by stages
that the CLI's own progress lines run together. This script times them apart:

- `import`: `import vke_jax` (jax, diffrax, equinox) in this process;
- `plant`: the thesis simulation as `reproduce` runs it (its solve kept with `--cache`);
- `trace + lower`: tracing the programs, one per estimator over every offset and seed
  (Python only: the persistent cache does not keep it);
- `compile`: XLA compile, or the load from the persistent cache with `--cache DIR`;
- `run`: the compiled programs on one thread per core (as `reproduce` runs them) and on
  one thread, best of `--repeats` calls;
- with `--one-program`, also one program of all the estimators (before 2026-12-24), and
  whether its numbers equal the per-estimator programs';
- with `--cache`, also the program as `reproduce` runs it there: its traced form kept in
  the cache folder (`vke_jax.exported_programs`), exported on the first run and loaded
  on later ones, against jax.jit's trace, lower, compile and first run;
- `tables`: summary_dict (the RMSE and consistency tables);
- `figures`: reproduction_figures (matplotlib), unless `--no-figures`.

With `--checkpoint-ab` it also lowers the program with the estimators as they are
(their scan step `jax.checkpoint`ed) and `for_forward_runs`, in alternating rounds, and
says whether the two lowered programs are the same text.

Run:  python benchmarks/bench_reproduce.py [--seeds 8] [--cache DIR] [--checkpoint-ab]
      [--repeats 2] [--no-figures] [--one-program]
Use the same `--cache DIR` twice for the warm numbers (the first run fills it).
"""

import argparse
import time
from concurrent.futures import ThreadPoolExecutor

T0 = time.perf_counter()
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import vke_jax  # noqa: E402, F401

IMPORT_S = time.perf_counter() - T0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--cache", help="persistent compilation cache folder (default: off)")
    ap.add_argument("--checkpoint-ab", action="store_true")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument(
        "--one-program",
        action="store_true",
        help="also time one program of all estimators (as before) and compare",
    )
    args = ap.parse_args()

    import jax.numpy as jnp

    from vke_jax._host import usable_cores
    from vke_jax.compilation_cache import enable_compilation_cache
    from vke_jax.estimators import for_forward_runs, get_estimators
    from vke_jax.vehicle.maneuvers import ThesisManeuver
    from vke_jax.vehicle.params import BurckhardtParams, VehicleParams
    from vke_jax.vehicle.plant import simulate
    from vke_jax.workflows import reproduction as rp
    from vke_jax.workflows.report import summary_dict

    if args.cache:
        enable_compilation_cache(args.cache)
    stages = {"import": IMPORT_S}

    t = time.perf_counter()
    # The solve is kept traced on disk where the cache is on (`simulate`, called eagerly).
    traj = jax.block_until_ready(simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(),
                                          rate=1000.0, duration=3.0))  # fmt: skip
    stages["plant"] = time.perf_counter() - t
    estimators = tuple(est.at_interval(1e-3) for est in get_estimators(rp.THESIS_ESTIMATORS))
    forward = tuple(for_forward_runs(est) for est in estimators)
    e = jnp.asarray(rp.THESIS_OFFSETS, float)
    keys = jax.vmap(jax.random.key)(jnp.arange(args.seeds))

    if args.checkpoint_ab:
        texts, times = {}, {"checkpointed": [], "for_forward_runs": []}
        for _ in range(2):
            for label, ests in (("checkpointed", estimators), ("for_forward_runs", forward)):
                jax.clear_caches()  # each lowering traces afresh
                t = time.perf_counter()
                texts[label] = rp._program.lower(traj, e, keys, ests, None).as_text()
                times[label].append(time.perf_counter() - t)
        for label, ts in times.items():
            print(f"trace + lower, {label}: " + ", ".join(f"{x:.2f}" for x in ts) + " s")
        same = texts["checkpointed"] == texts["for_forward_runs"]
        print(f"lowered programs the same text: {same}")
        jax.clear_caches()

    # As `reproduce` runs them: one program per estimator, the runs on one thread per core.
    t = time.perf_counter()
    lowered = [rp._program.lower(traj, e, keys, (est,), None) for est in forward]
    stages["trace + lower"] = time.perf_counter() - t
    t = time.perf_counter()
    compiled = [lo.compile() for lo in lowered]
    compile_s = time.perf_counter() - t
    stages["compile" + (" (or cache load)" if args.cache else "")] = compile_s

    def run_all(threads):
        def run(i):
            return jax.block_until_ready(compiled[i](traj, e, keys, (forward[i],), None))

        with ThreadPoolExecutor(threads) as pool:
            return {k: v for one in pool.map(run, range(len(forward))) for k, v in one.items()}

    threads = min(len(forward), usable_cores())
    first_run_s = None
    for label, count in ((f"run (best, {threads} threads)", threads), ("run (best, 1 thread)", 1)):
        runs = []
        for _ in range(max(args.repeats, 1)):
            t = time.perf_counter()
            out = run_all(count)
            runs.append(time.perf_counter() - t)
        stages[label] = min(runs)
        first_run_s = runs[0] if first_run_s is None else first_run_s
    if args.one_program:
        t = time.perf_counter()
        one = rp._program.lower(traj, e, keys, forward, None)
        lower_s = time.perf_counter() - t
        t = time.perf_counter()
        one = one.compile()
        one_compile_s = time.perf_counter() - t
        t = time.perf_counter()
        whole = jax.block_until_ready(one(traj, e, keys, forward, None))
        print(f"one program of all estimators: trace + lower {lower_s:.2f} s, compile "
              f"{one_compile_s:.2f} s, run {time.perf_counter() - t:.2f} s")  # fmt: skip
        pairs = zip(jax.tree.leaves(whole), jax.tree.leaves(out), strict=True)
        same = all(jax.numpy.array_equal(a, b, equal_nan=True) for a, b in pairs)
        print(f"per-estimator programs' numbers the same as one program's: {same}")
    if args.cache:
        # What `reproduce` does with the cache on: the traced programs kept on disk
        # (`exported_programs`), exported and compiled on the first run, loaded after.
        t = time.perf_counter()
        with ThreadPoolExecutor(threads) as pool:
            kept = list(pool.map(lambda est: jax.block_until_ready(
                rp._program(traj, e, keys, (est,), None)), forward))  # fmt: skip
        kept_s = time.perf_counter() - t
        how = "exported" if rp._program.stats["traced"] else "loaded"
        plain_s = stages["trace + lower"] + compile_s + first_run_s
        print(f"kept programs ({how}) + compile or cache load + run: {kept_s:.2f} s; jax.jit's "
              f"trace + lower + compile or cache load + run: {plain_s:.2f} s")  # fmt: skip
        kept = {k: v for one in kept for k, v in one.items()}
        pairs = zip(jax.tree.leaves(kept), jax.tree.leaves(out), strict=True)
        same = all(jax.numpy.array_equal(a, b, equal_nan=True) for a, b in pairs)
        print(f"kept programs' numbers the same as jax.jit's: {same}")
    rep = rp.Reproduction(traj=traj, offsets=e, seeds=jnp.arange(args.seeds),
                          estimators=estimators, runs=out)  # fmt: skip
    t = time.perf_counter()
    summary_dict(rep, rate_hz=1000.0, seeds=args.seeds)
    stages["tables"] = time.perf_counter() - t
    if not args.no_figures:
        from vke_jax.plots.reproduction import reproduction_figures

        t = time.perf_counter()
        reproduction_figures(rep)
        stages["figures"] = time.perf_counter() - t
    cache = f"on: {args.cache}" if args.cache else "off"
    print(f"vke reproduce stages, {len(rp.THESIS_OFFSETS)} offsets x {args.seeds} seeds x "
          f"{len(estimators)} estimators, cache {cache}:")  # fmt: skip
    for name, value in stages.items():
        print(f"  {name:28s} {value:6.2f} s")
    print(f"  {'sum':28s} {sum(stages.values()):6.2f} s")


if __name__ == "__main__":
    main()
