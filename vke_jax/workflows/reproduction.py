"""The thesis reproduction: every estimator, every offset, many noise seeds.

The plant does not depend on the offset or the seed, so it is simulated once; the sensor
noise does not depend on the offset or the estimator, so it is drawn once (one key per seed,
one small program); each estimator's filter is `vmap`ped over seeds and offsets inside one
`jit` per estimator, and the estimators' programs run side by side on threads.

Two integration modes of the same design models: "continuous-discrete" (the package
default, `run_filter`) and "continuous" (the thesis' Kalman-Bucy form,
`filters.continuous`), which also returns each solve's step statistics (Table 3).
"""

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._constants import ESTIMATE_NAMES, WINDOW
from .._host import usable_cores
from .._types import Array, Float
from ..estimators import AbstractEstimator, for_forward_runs, get_estimators, truth_of
from ..evaluation import consistency
from ..evaluation.metrics import rmse, stats_over_runs, window_mask
from ..exported_programs import persistent_program
from ..filters.continuous import ContinuousOptions, ContinuousStats, solve_failures, summarize_stats
from ..vehicle.maneuvers import ThesisManeuver
from ..vehicle.params import BurckhardtParams, VehicleParams
from ..vehicle.plant import Trajectory, simulate
from ..vehicle.sensors import sample_sensors_per_seed
from ..vehicle.tire import TireParams
from .montecarlo.batch import check_offsets_seeds, check_speeds

# The estimators of the thesis' comparison, in the order of its tables (registry names).
THESIS_ESTIMATORS = ("kinematic", "ls", "nd", "nd_thesis")
THESIS_OFFSETS = (0.1, 0.3, 0.5, 1.0)
THESIS_VX0 = 25.0  # the manoeuvre's initial speed [m/s] (eq (36); `simulate`'s default start)
MODES = ("continuous-discrete", "continuous")
# The thesis' Table 3 (ode45 at RelTol = AbsTol = 8e-4): smallest and mean step [s] of its
# two filters; an estimator's `thesis_filter` says which one it is a version of.
THESIS_TABLE3 = {
    "ls": {"min_step": 5.02e-13, "mean_step": 6.66e-5},
    "nd": {"min_step": 1.91e-18, "mean_step": 3.20e-5},
}


class EstimatorRuns(NamedTuple):
    """One estimator's results over offsets and seeds (E offsets, S seeds, T samples).

    Attributes:
        estimate, std: (E, S, T, 7) [vx, vy, r, Fxf, Fyf, Fxr, Fyr] and their std.
        lam: (E, S, T) lambda estimates (NaN where none). diverged: (E, S) flags.
        solve_stats: continuous mode: `ContinuousStats` with (E, S) leaves; else None.
        lam_std: (E, S, T) lambda's standard deviation (NaN where none).
    """

    estimate: Float[Array, "E S T 7"]
    std: Float[Array, "E S T 7"]
    lam: Float[Array, "E S T"]
    diverged: Array
    solve_stats: ContinuousStats | None
    lam_std: Float[Array, "E S T"] | None = None


class Reproduction(eqx.Module):
    """All estimates of a reproduction run.

    Attributes:
        traj: the true trajectory (T samples).
        offsets: (E,) initial offsets e. seeds: (S,) noise seeds.
        estimators: the estimators run, in order.
        runs: {estimator name: `EstimatorRuns`}.
        mode: "continuous-discrete" or "continuous".
    """

    traj: Trajectory
    offsets: Float[Array, " E"]
    seeds: Array
    estimators: tuple
    runs: dict
    mode: str = eqx.field(static=True, default="continuous-discrete")

    @property
    def estimate(self) -> dict:
        """{estimator name: (E, S, T, 7) estimates}."""
        return {est.name: self.runs[est.name].estimate for est in self.estimators}

    @property
    def std(self) -> dict:
        """{estimator name: (E, S, T, 7) standard deviations}."""
        return {est.name: self.runs[est.name].std for est in self.estimators}

    @property
    def lam(self) -> dict:
        """{estimator name: (E, S, T) lambda estimates}."""
        return {est.name: self.runs[est.name].lam for est in self.estimators}

    @property
    def diverged(self) -> dict:
        """{estimator name: (E, S) divergence flags}."""
        return {est.name: self.runs[est.name].diverged for est in self.estimators}

    @property
    def solve_stats(self) -> dict | None:
        """Continuous mode: {estimator name: `ContinuousStats`} of the filters; else None."""
        if self.mode != "continuous":
            return None
        runs = [self.runs[est.name] for est in self.estimators]
        return {est.name: r.solve_stats for est, r in zip(self.estimators, runs, strict=True)
                if r.solve_stats is not None}  # fmt: skip


def _estimate_all(traj, e, z, estimators, continuous):
    out = {}
    for est in estimators:
        run = est.run_record(traj, z, e, continuous=continuous)
        out[est.name] = EstimatorRuns(run.estimate, run.std, run.lam, run.diverged,
                                      run.solve_stats, run.lam_std)  # fmt: skip
    return out


# Module-level, with the estimators as arguments: a second `reproduce` of the same sizes
# reuses the compiled program (a jit of a closure made inside `reproduce` recompiled on
# every call), and a later process its traced program (`persistent_program`).
def _estimate_grid(traj, e, z, estimators, continuous):
    per_seed = jax.vmap(_estimate_all, in_axes=(None, None, 0, None, None))
    return jax.vmap(per_seed, in_axes=(None, 0, None, None, None))(
        traj, e, z, estimators, continuous
    )


_program = persistent_program(_estimate_grid)


def reproduce(
    *,
    estimators: Sequence[str | AbstractEstimator] = THESIS_ESTIMATORS,
    seeds: int = 8,
    offsets: Sequence[float] = THESIS_OFFSETS,
    rate: float = 1000.0,
    duration: float = 3.0,
    mode: str = "continuous-discrete",
    continuous: ContinuousOptions | None = None,
    progress: Callable[[str], None] | None = None,
    tire: TireParams | None = None,
    vehicle: VehicleParams | None = None,
) -> Reproduction:
    """Run the thesis manoeuvre and the estimators for every offset and `seeds` seeds.

    Seed i draws its sensor noise from `jax.random.key(i)`, so results are deterministic.

    Args:
        estimators: estimator objects or registry names (default: the thesis' four,
            `THESIS_ESTIMATORS`); e.g. `get_estimator("ls").replace(model=tuned)` for a
            tuned filter.
        seeds: number of noise seeds S (>= 1).
        offsets: initial offsets e [m/s, m/s, rad/s].
        rate: sensor rate [Hz]. duration: run length [s].
        mode: "continuous-discrete" (`run_filter`, the default) or "continuous" (the
            Kalman-Bucy form; estimators without a design model are unchanged).
        continuous: the continuous mode's solver settings (default `ContinuousOptions()`:
            Dopri5 at the thesis' 8e-4, information form).
        progress: called with a line of text at each stage.
        tire: the plant's tire law (default: the thesis' Burckhardt tire), e.g. a
            `MagicFormulaParams`; the estimators' design models keep their own (give them
            the same with `eqx.tree_at(lambda m: m.tire, ...)`).
        vehicle: the plant's car (default: the thesis' `VehicleParams()`); the estimators'
            design models keep their own, as with `tire`.

    Returns:
        A `Reproduction`.

    Example:
        >>> rep = reproduce(estimators=("kinematic",), seeds=1, offsets=(0.5,), rate=100.0)
        >>> rep.estimate["kinematic"].shape
        (1, 1, 301, 7)
    """
    estimators = tuple(est.at_interval(1.0 / rate) for est in get_estimators(estimators))
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}.")
    if len(offsets) == 0:
        raise ValueError("offsets must not be empty.")
    e, _ = check_offsets_seeds(offsets, None)  # finite
    check_speeds(np.full(e.shape, THESIS_VX0), e, estimators)
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}.")
    if mode == "continuous":
        continuous = ContinuousOptions() if continuous is None else continuous
    elif continuous is not None:
        raise ValueError("continuous options were given but mode is 'continuous-discrete'.")
    say = progress or (lambda _: None)
    say(f"simulating the thesis manoeuvre ({duration} s at {rate} Hz)")
    tire = BurckhardtParams() if tire is None else tire
    vehicle = VehicleParams() if vehicle is None else vehicle
    traj = simulate(vehicle, tire, ThesisManeuver(), rate=rate, duration=duration)
    e = jnp.asarray(offsets, float)
    # Drawn once for every estimator's program (`sample_sensors_per_seed`).
    z = sample_sensors_per_seed(traj, jax.vmap(jax.random.key)(jnp.arange(seeds)))

    say(f"compiling and running {len(offsets)} offsets x {seeds} seeds x "
        f"{len(estimators)} estimators, {mode} mode (one program per estimator)")  # fmt: skip
    forward = tuple(for_forward_runs(est) for est in estimators)  # nothing differentiates

    # One program per estimator, on as many threads as there are cores: one program keeps
    # ~1.3 of 2 cores busy, and while one thread compiles (XLA frees the GIL) another
    # traces. Each estimator's numbers are those of one program of them all, bit for bit
    # (the estimators share no operation; the sensor noise is an input of each).
    def run(est):
        return jax.block_until_ready(_program(traj, e, z, (est,), continuous))

    with ThreadPoolExecutor(max_workers=min(len(forward), usable_cores())) as pool:
        out = {name: runs for one in pool.map(run, forward) for name, runs in one.items()}
    return Reproduction(traj=traj, offsets=e, seeds=jnp.arange(seeds), estimators=estimators,
                        runs=out, mode=mode)  # fmt: skip


def summarize(rep: Reproduction, window: tuple[float, float] = WINDOW) -> list[dict]:
    """Per estimator and offset: RMSE mean/std over the non-diverged seeds, divergences.

    Returns:
        A list of {"estimator", "e", "rmse": {...}, "rmse_std": {...}, "diverged": k,
        "runs": S} dicts; quantities an estimator does not report are absent.
    """
    truth = truth_of(rep.traj)
    mask = window_mask(rep.traj.ts, window)
    rows = []
    for est in rep.estimators:
        runs = rep.runs[est.name]
        per_run = jax.vmap(jax.vmap(lambda x: rmse(x, truth, mask)))(runs.estimate)
        per_run = np.asarray(per_run)
        diverged = np.asarray(runs.diverged)
        for i, e in enumerate(np.asarray(rep.offsets)):
            ok = ~diverged[i]
            entry = {"estimator": est.name, "e": float(e), "rmse": {}, "rmse_std": {},
                     "diverged": int((~ok).sum()), "runs": int(ok.size)}  # fmt: skip
            for q in est.reported:
                stats = stats_over_runs(per_run[i][:, ESTIMATE_NAMES.index(q)], ok)
                entry["rmse"][q] = stats["mean"]
                entry["rmse_std"][q] = stats["std"]
            rows.append(entry)
    return rows


@jax.jit
def _coverage_sums_runs(estimate, std, truth, mask):
    """`coverage_sums` of every offset and seed: (E, S, T, k) inputs -> (E, S, k) each."""
    one = lambda x, s: consistency.coverage_sums(x - truth, s, mask)  # noqa: E731
    return jax.vmap(jax.vmap(one))(estimate, std)


def consistency_summary(rep: Reproduction, window: tuple[float, float] = WINDOW) -> list[dict]:
    """Per estimator and offset: 3-sigma coverage and mean z^2 of each reported quantity.

    Over the samples of `window` and every seed that did not diverge (diverged seeds are
    left out: their errors say nothing about the covariance); `consistency.coverage_table`
    pools them. The quantities are the estimator's `reported` ones and "lam" where it has
    lambda; one whose std is NaN everywhere (e.g. an unobservable state) is absent.

    Returns:
        A list of {"estimator", "e", "quantities": {q: {"cover3", "msz"}}, "diverged": k,
        "runs": S} dicts; "quantities" is empty for an estimator without a covariance or
        an offset where all S seeds diverged (then also "note": "all S runs diverged").

    Raises:
        ValueError: the window holds no sample of the run.
    """
    mask = jnp.asarray(consistency.check_window_samples(np.asarray(rep.traj.ts), window))
    truth = jnp.concatenate([truth_of(rep.traj), rep.traj.lam[:, None]], axis=-1)
    rows = []
    for est in rep.estimators:
        runs = rep.runs[est.name]
        lam_std = jnp.full_like(runs.lam, jnp.nan) if runs.lam_std is None else runs.lam_std
        estimate = jnp.concatenate([runs.estimate, runs.lam[..., None]], axis=-1)
        std = jnp.concatenate([runs.std, lam_std[..., None]], axis=-1)
        sums = _coverage_sums_runs(estimate, std, truth, mask)
        covered, z2, counted = (np.asarray(a) for a in sums)  # (E, S, 8) each
        names = (*est.reported, *(("lam",) if est.has_lambda else ()))
        keep = [consistency.COVERAGE_NAMES.index(q) for q in names]
        diverged = np.asarray(runs.diverged)
        for i, e in enumerate(np.asarray(rep.offsets)):
            ok = ~diverged[i]
            row = {"estimator": est.name, "e": float(e), "quantities": {},
                   "diverged": int((~ok).sum()), "runs": int(ok.size)}  # fmt: skip
            if ok.any():
                row["quantities"] = consistency.coverage_table(
                    names, covered[i][:, keep], z2[i][:, keep], counted[i][:, keep], ok
                )
            else:
                row["note"] = f"all {ok.size} runs diverged"
            rows.append(row)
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
    thesis_of = {est.name: THESIS_TABLE3.get(est.thesis_filter, {})
                 for est in rep.estimators if est.model is not None}  # fmt: skip
    for name, stats in rep.solve_stats.items():
        thesis = thesis_of[name]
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
