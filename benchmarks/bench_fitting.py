"""Cost of gradients through the filter: value_and_grad time / forward time and memory.

Targets (issue 5): value_and_grad at most 3x the forward time at B = 64 seeds over the full
3 s run at 1 kHz, with peak memory under 1 GiB; the scan step is `jax.checkpoint`ed by
default (`FilterOptions(checkpoint=True)`), and the un-checkpointed variant is measured
beside it. Memory is XLA's own accounting of the compiled program (arguments, outputs and
temporaries from `compiled.memory_analysis()`).

Run: python benchmarks/bench_fitting.py [--batch 64] [--filter ls|nd|...] [--repeats 3]
     [--variants reverse,plain,forward]
"""

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
from _timing import interleaved_best

import vke_jax as vk
from vke_jax.vehicle.sensors import sample_sensors_per_seed
from vke_jax.workflows.tuning import (
    TuningBatch,
    apply_unconstrained,
    initial_unconstrained,
    make_loss,
    preset_trainables,
    value_and_grad_of,
)


def _peak_bytes(compiled) -> float:
    m = compiled.memory_analysis()
    if m is None:
        return float("nan")
    return float(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)


def measure(
    filter_kind: str,
    batch_size: int,
    checkpoint: bool,
    repeats: int,
    gradient: str = "reverse",
    structured: bool = True,
) -> dict:
    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver())
    keys = jax.vmap(jax.random.key)(jnp.arange(batch_size))
    z = sample_sensors_per_seed(traj, keys)
    batch = TuningBatch(traj, z, jnp.full((batch_size,), 0.5))
    est = vk.get_estimator(filter_kind)
    model = est.model
    # The tire shape where the model has one (ND), else the process noise (LS).
    targets = ["burckhardt"] if hasattr(model, "tire") else ["q"]
    options = dataclasses.replace(est.options, checkpoint=checkpoint, structured=structured)
    trainables = preset_trainables(est, targets)
    loss = make_loss("rmse", est, options=options)
    theta = initial_unconstrained(model, trainables)

    def f(th, batch):
        return loss(apply_unconstrained(model, trainables, th), batch)

    # What `fit(..., gradient=...)` runs.
    def value_and_grad(th, batch):
        return value_and_grad_of(lambda t: f(t, batch), gradient)(th)

    fwd = jax.jit(f).lower(theta, batch).compile()
    start = time.perf_counter()
    vag = jax.jit(value_and_grad).lower(theta, batch).compile()
    compile_s = time.perf_counter() - start
    # Interleaved, after an untimed call of each: the box's drift stays out of the ratio.
    t_fwd, t_vag = interleaved_best([lambda: fwd(theta, batch), lambda: vag(theta, batch)],
                                    repeats, warmup=True)  # fmt: skip
    gib = 2.0**30
    return {"filter": filter_kind, "B": batch_size, "checkpoint": checkpoint,
            "gradient": gradient, "structured": structured, "grad_compile_s": compile_s,
            "forward_s": t_fwd, "value_and_grad_s": t_vag, "ratio": t_vag / t_fwd,
            "forward_GiB": _peak_bytes(fwd) / gib, "grad_GiB": _peak_bytes(vag) / gib}  # fmt: skip


def main() -> None:
    """Print the table for the requested filter and batch size."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    filters = [n for n in vk.estimator_names() if vk.get_estimator(n).model is not None]
    parser.add_argument("--filter", choices=filters, default="ls",
                        help="a registered filter estimator")  # fmt: skip
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--variants", default="reverse,plain,forward",
                        help="rows: reverse (checkpointed), plain (reverse, no checkpoint), "
                        "forward (forward mode)")  # fmt: skip
    args = parser.parse_args()
    variants = {"reverse": (True, "reverse"), "plain": (False, "reverse"),
                "forward": (True, "forward")}  # fmt: skip
    print(f"{'filter':6} {'B':>5} {'mode':>8} {'ckpt':>5} {'fwd [s]':>9} {'v&g [s]':>9} "
          f"{'ratio':>6} {'compile':>8} {'fwd GiB':>8} {'v&g GiB':>8}")  # fmt: skip
    for name in args.variants.split(","):
        checkpoint, gradient = variants[name]
        r = measure(args.filter, args.batch, checkpoint, args.repeats, gradient)
        print(f"{r['filter']:6} {r['B']:5d} {r['gradient']:>8} {str(r['checkpoint']):>5} "
              f"{r['forward_s']:9.3f} {r['value_and_grad_s']:9.3f} {r['ratio']:6.2f} "
              f"{r['grad_compile_s']:8.1f} {r['forward_GiB']:8.3f} "
              f"{r['grad_GiB']:8.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
