"""The thesis reproduction: every estimator, every offset, many noise seeds, one program.

The plant does not depend on the offset or the seed, so it is simulated once; the sensor
noise (one key per seed) and the filters are `vmap`ped over seeds and offsets inside one
`jit`.

Two integration modes of the same design models: "continuous-discrete" (the package
default, `run_filter`) and "continuous" (the thesis' Kalman-Bucy form,
`filters.continuous`), which also returns each solve's step statistics (Table 3).
"""

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._constants import ESTIMATE_NAMES
from .._types import Array, Float
from ..estimators import (
    CONTINUOUS_ND_SUSPENSION_P0,
    DEFAULT_ND_OPTIONS,
    THESIS_ND_OPTIONS,
    default_nd_model,
    run_kinematic,
    run_ls,
    run_nd,
    thesis_nd_model,
    truth_of,
)
from ..evaluation.metrics import rmse, window_mask
from ..filters.continuous import ContinuousOptions, solve_failures, summarize_stats
from ..filters.models.linear_stochastic import LinearStochasticModel
from ..vehicle.maneuvers import ThesisManeuver
from ..vehicle.params import BurckhardtParams, VehicleParams
from ..vehicle.plant import Trajectory, simulate
from ..vehicle.sensors import sample_sensors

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
MODES = ("continuous-discrete", "continuous")
# The thesis' Table 3 (ode45 at RelTol = AbsTol = 8e-4): smallest and mean step [s].
THESIS_TABLE3 = {
    "ls": {"min_step": 5.02e-13, "mean_step": 6.66e-5},
    "nd": {"min_step": 1.91e-18, "mean_step": 3.20e-5},
}


class Reproduction(eqx.Module):
    """All estimates of a reproduction run.

    Attributes:
        traj: the true trajectory (T samples).
        offsets: (E,) initial offsets e. seeds: (S,) noise seeds.
        estimate, std: {estimator: (E, S, T, 7)} [vx, vy, r, Fxf, Fyf, Fxr, Fyr] and std.
        lam: {estimator: (E, S, T)} lambda estimates (NaN where none).
        diverged: {estimator: (E, S)} divergence flags.
        mode: "continuous-discrete" or "continuous".
        solve_stats: continuous mode: {"ls" | "nd" | "nd_thesis": ContinuousStats with
            (E, S) leaves}; otherwise None.
    """

    traj: Trajectory
    offsets: Float[Array, " E"]
    seeds: Array
    estimate: dict
    std: dict
    lam: dict
    diverged: dict
    mode: str = eqx.field(static=True, default="continuous-discrete")
    solve_stats: dict | None = None


def _estimate_all(traj, e, key, ls_model, nd_model, nd_thesis, continuous):
    z = sample_sensors(traj, key=key)
    runs = {
        "kinematic": run_kinematic(traj, z),
        "ls": run_ls(traj, z, e, model=ls_model, continuous=continuous),
        "nd": run_nd(traj, z, e, model=nd_model, options=DEFAULT_ND_OPTIONS,
                     suspension_P0=None if continuous is None else CONTINUOUS_ND_SUSPENSION_P0,
                     continuous=continuous),
        "nd_thesis": run_nd(
            traj, z, e, model=nd_thesis, options=THESIS_ND_OPTIONS, suspension_P0=None,
            continuous=continuous,
        ),
    }  # fmt: skip
    return {name: (r.estimate, r.std, r.lam, r.diverged, r.solve_stats) for name, r in runs.items()}


# Module-level, with the models as arguments: a second `reproduce` of the same sizes reuses
# the compiled program (a jit of a closure made inside `reproduce` recompiled on every call).
@eqx.filter_jit
def _program(traj, e, keys, ls_model, nd_model, nd_thesis, continuous):
    per_seed = jax.vmap(_estimate_all, in_axes=(None, None, 0, None, None, None, None))
    return jax.vmap(per_seed, in_axes=(None, 0, None, None, None, None, None))(
        traj, e, keys, ls_model, nd_model, nd_thesis, continuous
    )


def reproduce(
    *,
    seeds: int = 8,
    offsets: Sequence[float] = THESIS_OFFSETS,
    rate: float = 1000.0,
    duration: float = 3.0,
    ls_model: LinearStochasticModel | None = None,
    nd_model=None,
    mode: str = "continuous-discrete",
    continuous: ContinuousOptions | None = None,
    progress: Callable[[str], None] | None = None,
) -> Reproduction:
    """Run the thesis manoeuvre and all estimators for every offset and `seeds` seeds.

    Seed i draws its sensor noise from `jax.random.key(i)`, so results are deterministic.

    Args:
        seeds: number of noise seeds S (>= 1).
        offsets: initial offsets e [m/s, m/s, rad/s].
        rate: sensor rate [Hz]. duration: run length [s].
        ls_model, nd_model: design models (defaults: thesis LS; robust default ND).
        mode: "continuous-discrete" (`run_filter`, the default) or "continuous" (the
            Kalman-Bucy form; kinematic unchanged).
        continuous: the continuous mode's solver settings (default `ContinuousOptions()`:
            Dopri5 at the thesis' 8e-4, information form).
        progress: called with a line of text at each stage.

    Returns:
        A `Reproduction`.
    """
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}.")
    if len(offsets) == 0:
        raise ValueError("offsets must not be empty.")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}.")
    if mode == "continuous":
        continuous = ContinuousOptions() if continuous is None else continuous
    elif continuous is not None:
        raise ValueError("continuous options were given but mode is 'continuous-discrete'.")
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
        f"{len(ESTIMATORS)} estimators, {mode} mode (one program)")  # fmt: skip
    out = jax.block_until_ready(_program(traj, e, keys, ls_model, nd_model, nd_thesis, continuous))
    return Reproduction(
        traj=traj,
        offsets=e,
        seeds=jnp.arange(seeds),
        estimate={k: v[0] for k, v in out.items()},
        std={k: v[1] for k, v in out.items()},
        lam={k: v[2] for k, v in out.items()},
        diverged={k: v[3] for k, v in out.items()},
        mode=mode,
        solve_stats=None if continuous is None else {
            k: v[4] for k, v in out.items() if v[4] is not None
        },
    )  # fmt: skip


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


def step_statistics(rep: Reproduction) -> list[dict]:
    """Per estimator and offset: Table-3-like step statistics of a continuous-mode run.

    Returns:
        A list of {"estimator", "e", "runs", "failed", "accepted_mean", "rejected_mean",
        "min_step" [s], "mean_step" [s], "thesis_min_step", "thesis_mean_step" (None
        where the thesis has no number), "failures": [one line per failed solve]}.

    Raises:
        ValueError: when `rep` is not a continuous-mode reproduction.
    """
    if rep.solve_stats is None:
        raise ValueError("step statistics exist only for a mode='continuous' reproduction.")
    rows = []
    seeds = np.asarray(rep.seeds)
    for name, stats in rep.solve_stats.items():
        thesis = THESIS_TABLE3.get(name.removesuffix("_thesis"), {})
        for i, e in enumerate(np.asarray(rep.offsets)):
            one = jax.tree.map(lambda leaf, i=i: leaf[i], stats)
            row = {"estimator": name, "e": float(e), **summarize_stats(one)}
            row["thesis_min_step"] = thesis.get("min_step")
            row["thesis_mean_step"] = thesis.get("mean_step")
            row["failures"] = solve_failures(
                one, labels=lambda idx, e=e, name=name: f"{name} e={e:g} seed {int(seeds[idx[0]])}"
            )
            rows.append(row)
    return rows
