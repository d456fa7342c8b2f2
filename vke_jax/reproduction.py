"""The thesis reproduction: every estimator, every offset, many noise seeds, one program.

The plant does not depend on the offset or the seed, so it is simulated once; the sensor
noise (one key per seed) and the filters are `vmap`ped over seeds and offsets inside one
`jit`.
"""

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._types import Array, Float
from .estimators import (
    DEFAULT_ND_OPTIONS,
    ESTIMATE_NAMES,
    THESIS_ND_OPTIONS,
    default_nd_model,
    run_kinematic,
    run_ls,
    run_nd,
    thesis_nd_model,
    truth_of,
)
from .filters.linear_stochastic import LinearStochasticModel
from .maneuvers import ThesisManeuver
from .metrics import rmse, window_mask
from .sensors import sample_sensors
from .vehicle.params import BurckhardtParams, VehicleParams
from .vehicle.plant import Trajectory, simulate

ESTIMATORS = ("kinematic", "ls", "nd", "nd_thesis")
# Quantities each estimator reports (the kinematic one has only vx, vy).
REPORTED = {
    "kinematic": ("vx", "vy"),
    "ls": ESTIMATE_NAMES,
    "nd": ESTIMATE_NAMES,
    "nd_thesis": ESTIMATE_NAMES,
}
THESIS_OFFSETS = (0.1, 0.3, 0.5, 1.0)
WINDOW = (0.5, 3.0)


class Reproduction(eqx.Module):
    """All estimates of a reproduction run.

    Attributes:
        traj: the true trajectory (T samples).
        offsets: (E,) initial offsets e. seeds: (S,) noise seeds.
        estimate, std: {estimator: (E, S, T, 7)} [vx, vy, r, Fxf, Fyf, Fxr, Fyr] and std.
        lam: {estimator: (E, S, T)} lambda estimates (NaN where none).
        diverged: {estimator: (E, S)} divergence flags.
    """

    traj: Trajectory
    offsets: Float[Array, " E"]
    seeds: Array
    estimate: dict
    std: dict
    lam: dict
    diverged: dict


def _estimate_all(traj, e, key, ls_model, nd_model, nd_thesis):
    z = sample_sensors(traj, key=key)
    runs = {
        "kinematic": run_kinematic(traj, z),
        "ls": run_ls(traj, z, e, model=ls_model),
        "nd": run_nd(traj, z, e, model=nd_model, options=DEFAULT_ND_OPTIONS),
        "nd_thesis": run_nd(
            traj, z, e, model=nd_thesis, options=THESIS_ND_OPTIONS, suspension_P0=None
        ),
    }
    return {name: (r.estimate, r.std, r.lam, r.diverged) for name, r in runs.items()}


# Module-level, with the models as arguments: a second `reproduce` of the same sizes reuses
# the compiled program (a jit of a closure made inside `reproduce` recompiled on every call).
@eqx.filter_jit
def _program(traj, e, keys, ls_model, nd_model, nd_thesis):
    per_seed = jax.vmap(_estimate_all, in_axes=(None, None, 0, None, None, None))
    return jax.vmap(per_seed, in_axes=(None, 0, None, None, None, None))(
        traj, e, keys, ls_model, nd_model, nd_thesis
    )


def reproduce(
    *,
    seeds: int = 8,
    offsets: Sequence[float] = THESIS_OFFSETS,
    rate: float = 1000.0,
    duration: float = 3.0,
    ls_model: LinearStochasticModel | None = None,
    nd_model=None,
    progress: Callable[[str], None] | None = None,
) -> Reproduction:
    """Run the thesis manoeuvre and all estimators for every offset and `seeds` seeds.

    Seed i draws its sensor noise from `jax.random.key(i)`, so results are deterministic.

    Args:
        seeds: number of noise seeds S (>= 1).
        offsets: initial offsets e [m/s, m/s, rad/s].
        rate: sensor rate [Hz]. duration: run length [s].
        ls_model, nd_model: design models (defaults: thesis LS; robust default ND).
        progress: called with a line of text at each stage.

    Returns:
        A `Reproduction`.
    """
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}.")
    if len(offsets) == 0:
        raise ValueError("offsets must not be empty.")
    say = progress or (lambda _: None)
    ls_model = LinearStochasticModel() if ls_model is None else ls_model
    nd_model = default_nd_model() if nd_model is None else nd_model
    nd_thesis = thesis_nd_model()
    say(f"simulating the thesis manoeuvre ({duration} s at {rate} Hz)")
    traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=rate,
                    duration=duration)  # fmt: skip
    e = jnp.asarray(offsets, float)
    keys = jax.vmap(jax.random.key)(jnp.arange(seeds))

    say(f"compiling and running {len(offsets)} offsets x {seeds} seeds x "
        f"{len(ESTIMATORS)} estimators (one program)")  # fmt: skip
    out = jax.block_until_ready(_program(traj, e, keys, ls_model, nd_model, nd_thesis))
    return Reproduction(
        traj=traj,
        offsets=e,
        seeds=jnp.arange(seeds),
        estimate={k: v[0] for k, v in out.items()},
        std={k: v[1] for k, v in out.items()},
        lam={k: v[2] for k, v in out.items()},
        diverged={k: v[3] for k, v in out.items()},
    )


def summarize(rep: Reproduction, window: tuple[float, float] = WINDOW) -> list[dict]:
    """Per estimator and offset: RMSE mean/std over the non-diverged seeds, divergences.

    Returns:
        A list of {"estimator", "e", "rmse": {...}, "rmse_std": {...}, "diverged": k,
        "runs": S} dicts; quantities an estimator does not report are absent.
    """
    truth = truth_of(rep.traj)
    mask = window_mask(rep.traj.ts, window)
    rows = []
    for name in ESTIMATORS:
        per_run = jax.vmap(jax.vmap(lambda est: rmse(est, truth, mask)))(rep.estimate[name])
        per_run = np.asarray(per_run)
        diverged = np.asarray(rep.diverged[name])
        for i, e in enumerate(np.asarray(rep.offsets)):
            ok = ~diverged[i]
            values = per_run[i][ok]
            entry = {"estimator": name, "e": float(e), "rmse": {}, "rmse_std": {},
                     "diverged": int((~ok).sum()), "runs": int(ok.size)}  # fmt: skip
            for q in REPORTED[name]:
                j = ESTIMATE_NAMES.index(q)
                entry["rmse"][q] = float(values[:, j].mean()) if values.size else None
                entry["rmse_std"][q] = float(values[:, j].std()) if values.size else None
            rows.append(entry)
    return rows
