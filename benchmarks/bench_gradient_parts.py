"""What makes the ND gradient program large: its size with one part of the filter taken out.

The speed issue's ND gradient program (target 3: <= 25 s to compile) is ~4x its forward
program in StableHLO lines and ~10x in XLA's optimised HLO. This script lowers the `nll`
loss of `test_gradients_agree_with_central_differences` (2 seeds, 0.4 s at 200 Hz, the
Burckhardt trainables), forward and `jax.grad`, for the default `nd` and for variants
with one part removed, and prints the lines of each lowered program and the time to
trace and lower it. Nothing is compiled (a compile of the default takes ~60 s).

The variants change the filter (they are not estimators to use), one each:
- `no_gain_scale`: `NDWheelStateModel.gain_scale` returns None (no lambda gain factor, whose
  second derivatives of h become third derivatives in the gradient);
- `no_adaptive`: `adaptive_noise` returns None (no jump tests, no coasting walk);
- `no_splits`: `FilterOptions(splits=1)` (no split-update branch for the first samples);
- `no_constrain`: `FilterOptions(constrain=False)` (no PDF truncation).

Run:  python benchmarks/bench_gradient_parts.py [variant ...]   (default: all, each in a
      fresh process)
"""

import dataclasses
import subprocess
import sys
import time

VARIANTS = ("default", "no_gain_scale", "no_adaptive", "no_splits", "no_constrain")


def measure(variant: str) -> str:
    """One line: the forward and gradient programs' StableHLO lines and lowering times."""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import vke_jax as vk
    from vke_jax.filters.models.nd_wheel_states import NDWheelStateModel
    from vke_jax.vehicle.sensors import sample_sensors_per_seed
    from vke_jax.workflows.tuning import (
        TuningBatch,
        apply_unconstrained,
        initial_unconstrained,
        make_loss,
        preset_trainables,
    )

    if variant == "no_gain_scale":
        NDWheelStateModel.gain_scale = lambda self, x, P, u, present: None
    elif variant == "no_adaptive":
        NDWheelStateModel.adaptive_noise = lambda self, *args: None
    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
                       rate=200.0, duration=0.4)  # fmt: skip
    keys = jax.vmap(jax.random.key)(jnp.asarray([0, 1]))
    z = sample_sensors_per_seed(traj, keys)
    batch = TuningBatch(traj, z, jnp.full((2,), 0.5))
    est = vk.get_estimator("nd")
    if variant == "no_splits":
        est = est.replace(options=dataclasses.replace(est.options, splits=1))
    elif variant == "no_constrain":
        est = est.replace(options=dataclasses.replace(est.options, constrain=False))
    trainables = preset_trainables("nd", ("burckhardt",))
    loss = make_loss("nll", est, window=(0.1, 0.4))
    theta = initial_unconstrained(est.model, trainables)

    def f(th):
        return loss(apply_unconstrained(est.model, trainables, th), batch)

    parts = []
    for label, fn in (("forward", f), ("grad", jax.grad(f))):
        start = time.perf_counter()
        text = jax.jit(fn).lower(theta).as_text()
        parts.append(f"{label} {text.count(chr(10)):6d} lines, lowered in "
                     f"{time.perf_counter() - start:4.1f} s")  # fmt: skip
    return f"{variant:14s} " + " | ".join(parts)


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        print(measure(sys.argv[2]), flush=True)
        return
    for variant in sys.argv[1:] or VARIANTS:
        if variant not in VARIANTS:
            raise SystemExit(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
        out = subprocess.run([sys.executable, __file__, "--child", variant],
                             capture_output=True, text=True, check=True)  # fmt: skip
        print(out.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
