"""Cost of gradients through the filter: value_and_grad time / forward time and memory.

Targets (issue 5): value_and_grad at most 3x the forward time at B = 64 seeds over the full
3 s run at 1 kHz, with peak memory under 1 GiB; the scan step is `jax.checkpoint`ed by
default (`FilterOptions(checkpoint=True)`), and the un-checkpointed variant is measured
beside it. Memory is XLA's own accounting of the compiled program (arguments, outputs and
temporaries from `compiled.memory_analysis()`).

Run: python benchmarks/bench_fitting.py [--batch 64] [--filter ls|nd] [--repeats 3]
"""

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp

import vke_jax as vk
from vke_jax.filters.ekf import FilterOptions
from vke_jax.fitting import (
    TuningBatch,
    apply_unconstrained,
    initial_unconstrained,
    make_loss,
    preset_trainables,
)


def _best(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return min(times)


def _peak_bytes(compiled) -> float:
    m = compiled.memory_analysis()
    if m is None:
        return float("nan")
    return float(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)


def measure(filter_kind: str, batch_size: int, checkpoint: bool, repeats: int) -> dict:
    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver())
    keys = jax.vmap(jax.random.key)(jnp.arange(batch_size))
    z = jax.vmap(lambda k: vk.sample_sensors(traj, key=k))(keys)
    batch = TuningBatch(traj, z, jnp.full((batch_size,), 0.5))
    if filter_kind == "ls":
        model, targets = vk.LinearStochasticModel(), ["q"]
        options = FilterOptions(checkpoint=checkpoint)
    else:
        model, targets = vk.default_nd_model(), ["burckhardt"]
        base = vk.DEFAULT_ND_OPTIONS
        options = dataclasses.replace(base, checkpoint=checkpoint)
    trainables = preset_trainables(filter_kind, targets)
    loss = make_loss("rmse", filter_kind, options=options)
    theta = initial_unconstrained(model, trainables)

    def f(th, batch):
        return loss(apply_unconstrained(model, trainables, th), batch)

    fwd = jax.jit(f).lower(theta, batch).compile()
    vag = jax.jit(jax.value_and_grad(f)).lower(theta, batch).compile()
    t_fwd = _best(lambda: fwd(theta, batch), repeats)
    t_vag = _best(lambda: vag(theta, batch), repeats)
    gib = 2.0**30
    return {"filter": filter_kind, "B": batch_size, "checkpoint": checkpoint,
            "forward_s": t_fwd, "value_and_grad_s": t_vag, "ratio": t_vag / t_fwd,
            "forward_GiB": _peak_bytes(fwd) / gib, "grad_GiB": _peak_bytes(vag) / gib}  # fmt: skip


def main() -> None:
    """Print the table for the requested filter and batch size."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--filter", choices=("ls", "nd"), default="ls")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"{'filter':6} {'B':>5} {'ckpt':>5} {'fwd [s]':>9} {'v&g [s]':>9} {'ratio':>6} "
          f"{'fwd GiB':>8} {'v&g GiB':>8}")  # fmt: skip
    for checkpoint in (True, False):
        r = measure(args.filter, args.batch, checkpoint, args.repeats)
        print(f"{r['filter']:6} {r['B']:5d} {str(r['checkpoint']):>5} {r['forward_s']:9.3f} "
              f"{r['value_and_grad_s']:9.3f} {r['ratio']:6.2f} {r['forward_GiB']:8.3f} "
              f"{r['grad_GiB']:8.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
