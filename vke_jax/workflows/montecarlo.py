"""Monte-Carlo batches: simulate, sample sensors, run the estimators, reduce to metrics.

`monte_carlo` takes a batch described as data (offsets e, noise seeds, a manoeuvre whose
numeric leaves may carry a batch axis, vehicle/tire/initial-speed dispersions drawn from a
key) and runs it as one compiled program per chunk shape:

- the program simulates the plant (once per chunk and device when nothing about the plant
  varies between runs, per run otherwise), samples the sensors with `jax.random.key(seed)`,
  runs the chosen estimators ("kinematic", "ls", "nd") and reduces every run to a few
  numbers (RMSE per quantity over a window, time-averaged NEES and NIS, convergence and
  lambda-recovery times, a divergence flag) plus per-sample sums over the chunk's runs
  (for ANEES/ANIS and error envelopes). Full trajectories come back only when `keep > 0`,
  and the host keeps only the first `keep` runs;
- a large batch is cut into chunks of `chunk_size` runs (the last one padded by repeating
  the last run and masking it out); every chunk goes through the same compiled executable,
  so peak memory is set by the chunk size, not by the number of chunks; a tqdm bar counts
  chunks;
- each chunk is sharded over the devices along the batch axis: a 1-D `jax.sharding.Mesh`
  named "batch", the runs' inputs placed with `NamedSharding(mesh, P("batch"))`, the data
  all runs share (design models, a common plant) baked into the executable as constants,
  the per-device work written with `jax.shard_map`. There are no collectives: each device
  reduces its own runs and the host adds the per-device sums.

Devices. On CPU, JAX exposes one device unless told otherwise *before it initialises its
backend*: `jax.config.update("jax_num_cpu_devices", K)` at the start of the program (or
`XLA_FLAGS=--xla_force_host_platform_device_count=K`); `vke montecarlo --devices K` does
this for you. A GPU machine shows its GPUs as devices.

Multi-host recipe (a cluster of hosts, each with its local accelerators): start the same
script on every host and call, before anything else touches JAX,

    jax.distributed.initialize(coordinator_address="host0:1234", num_processes=H,
                               process_id=i)

(on SLURM or Cloud TPU the arguments are found automatically: `jax.distributed.initialize()`).
`jax.devices()` then lists the devices of all hosts, and `monte_carlo(..., devices=None)`
builds its mesh over all of them. Every process must call `monte_carlo` with the same batch
(same offsets, seeds and key): each places its local part of every chunk and runs the same
program; per-run results are gathered to every host by `jax.device_get` of the outputs
(with `jax.experimental.multihost_utils.process_allgather` where arrays are not fully
addressable). Write the files from process 0 only (`jax.process_index() == 0`). The
single-host paths (1 device, 2 CPU devices, 1 GPU) are what the tests check.

Example:
    >>> import numpy as np
    >>> from vke_jax.workflows.montecarlo import monte_carlo
    >>> res = monte_carlo(np.linspace(0, 1, 16), estimators=("nd",))  # doctest: +SKIP
    >>> res.summary()["nd"]["rmse_mean"]["vx"]  # doctest: +SKIP
"""

import dataclasses
import functools
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .._checks import as_covariance
from .._constants import ESTIMATE_NAMES
from .._types import ArrayLike, PRNGKeyArray, RealLike
from ..estimators import (
    DEFAULT_ND_OPTIONS,
    default_nd_model,
    run_kinematic,
    run_ls,
    run_nd,
    truth_of,
)
from ..evaluation import consistency
from ..evaluation.metrics import rmse, window_mask
from ..filters.ekf import FilterOptions
from ..filters.models.linear_stochastic import FORCE_INDEX, LinearStochasticModel
from ..filters.models.nonlinear_deterministic import NonlinearDeterministicModel
from ..vehicle.maneuvers import AbstractManeuver, ThesisManeuver
from ..vehicle.params import DEFAULT_R0, BurckhardtParams, VehicleParams
from ..vehicle.plant import MIN_SPEED, initial_state, sample_times, simulate
from ..vehicle.sensors import sample_sensors

ESTIMATORS = ("kinematic", "ls", "nd")
REPORTED = {"kinematic": ("vx", "vy"), "ls": ESTIMATE_NAMES, "nd": ESTIMATE_NAMES}
WINDOW = (0.5, 3.0)
# Half-widths of the convergence bands of [vx, vy, r, Fxf, Fyf, Fxr, Fyr] [m/s, m/s, rad/s, N].
CONVERGE_BAND = {"vx": 0.1, "vy": 0.1, "r": 0.01, "Fxf": 200.0, "Fyf": 200.0, "Fxr": 200.0,
                 "Fyr": 200.0}  # fmt: skip
DEFAULT_CHUNK = 64
# States with a known truth, in each filter's state order (their NEES dof is their count).
# ND: [vx, vy, r, z_s, z_s_dot, theta, theta_dot, lambda] from the plant's
# [vx, vy, r, wf, wr, z_s, theta, z_s_dot, theta_dot] and the road's lambda.
_ND_TRUTH_FROM_PLANT = (0, 1, 2, 5, 7, 6, 8)
# LS: [vx, vy, r, wf, wr] and the four force levels (their derivatives have no truth).
_LS_NEES_STATES = (0, 1, 2, 3, 4, *FORCE_INDEX)
NEES_DOF = {"ls": len(_LS_NEES_STATES), "nd": 8}
NIS_DOF = {"ls": 5, "nd": 3}
# VehicleParams leaves that must stay > 0 (the others >= 0; Kb also <= 1).
_STRICTLY_POSITIVE = ("m", "mb", "mf", "mr", "Iz", "Ip", "Iw", "Lf", "Lr", "Rw", "Ksf", "Ksr",
                      "g", "c1", "c2")  # fmt: skip


class Dispersion(eqx.Module):
    """Random per-run parameter variations: relative standard deviations per leaf.

    Run i uses value * (1 + std * n_i), n_i ~ N(0, 1) drawn from the key given to
    `monte_carlo` (independently per leaf and run). The filters keep the nominal
    parameters: a dispersion is a model mismatch the estimators must tolerate.

    Attributes:
        vehicle: {VehicleParams field: relative std}, e.g. {"m": 0.05, "Iz": 0.1}.
        tire: {BurckhardtParams field: relative std}, e.g. {"c1": 0.05}.
        maneuver: {manoeuvre field (scalar): relative std}, e.g. {"torque": 0.1}.
        vx0: relative std of the initial speed [-].
    """

    vehicle: dict = eqx.field(default_factory=dict)
    tire: dict = eqx.field(default_factory=dict)
    maneuver: dict = eqx.field(default_factory=dict)
    vx0: RealLike = 0.0


class MonteCarloResult(eqx.Module):
    """Per-run metrics and per-sample aggregates of a Monte-Carlo batch (NumPy arrays).

    Attributes:
        offsets, seeds, vx0: (B,) the runs' offsets e, noise seeds and true initial speeds.
        ts: (T,) sample times [s]. window: the RMSE/consistency window [s].
        estimators: the estimators run.
        per_run: {estimator: {metric: array}} with, per run: "rmse" (B, 7) over the window
            ([vx, vy, r, Fxf, Fyf, Fxr, Fyr]; NaN where not reported), "nees_mean",
            "nis_mean" (B,) over the window, "diverged" (B,) bool, "diverged_time" (B,) [s]
            (NaN if not), "converge_time" (B, 7) [s] (`consistency.time_to_converge` with
            `CONVERGE_BAND`), "lam_rmse" (B,), "lam_recovery_time" (B,) [s] (ND only,
            NaN otherwise), "nonfinite" (B,) bool (a NaN/inf in a reported estimate).
        per_step: {estimator: {...}}: "anees", "anis" (T,) over the runs that did not
            diverge, "runs_ok" (), "err_mean", "err_std" (T, 7) error envelope.
        kept: {"truth": (K, T, 7), "truth_lam": (K, T), estimator: {"estimate", "std"
            (K, T, 7), "lam" (K, T)}} for the first K runs, or None.
        devices, chunk_size: how it ran. compile_s, run_s, wall_s: compile time, time of the
            chunks after compiling, total time of the call [s].
    """

    offsets: np.ndarray
    seeds: np.ndarray
    vx0: np.ndarray
    ts: np.ndarray
    window: tuple
    estimators: tuple
    per_run: dict
    per_step: dict
    kept: dict | None
    devices: int
    chunk_size: int
    compile_s: float
    run_s: float
    wall_s: float

    @property
    def runs(self) -> int:
        return int(self.offsets.shape[0])

    def summary(self, probability: float = 0.95) -> dict:
        """{estimator: {"rmse_mean", "rmse_p95", "rmse_std": {q: ...}, "diverged",
        "nonfinite", "anees", "anis", "nees_bounds", "nis_bounds", ...}}.

        RMSE statistics are over the runs that did not diverge; "anees"/"anis" are the
        per-sample ANEES/ANIS averaged over the window, and the bounds are `chi2_bounds`
        for that number of runs.
        """
        in_window = (self.ts >= self.window[0]) & (self.ts <= self.window[1])
        out = {}
        for name in self.estimators:
            run, step = self.per_run[name], self.per_step[name]
            ok = ~run["diverged"]
            entry = {"rmse_mean": {}, "rmse_p95": {}, "rmse_std": {}, "converge_time_median": {},
                     "converged_fraction": {}}  # fmt: skip
            for q in REPORTED[name]:
                j = ESTIMATE_NAMES.index(q)
                values = run["rmse"][ok, j]
                have = values.size > 0
                entry["rmse_mean"][q] = float(np.mean(values)) if have else None
                entry["rmse_p95"][q] = float(np.percentile(values, 95)) if have else None
                entry["rmse_std"][q] = float(np.std(values)) if have else None
                tc = run["converge_time"][ok, j]
                done = np.isfinite(tc)
                entry["converge_time_median"][q] = (
                    float(np.median(tc[done])) if done.any() else None
                )
                entry["converged_fraction"][q] = float(done.mean()) if have else None
            entry["diverged"] = int(run["diverged"].sum())
            entry["nonfinite"] = int(run["nonfinite"].sum())
            n_ok = int(step["runs_ok"])
            entry["runs_ok"] = n_ok
            if name in NEES_DOF and n_ok > 0:
                for stat, dof in (("nees", NEES_DOF[name]), ("nis", NIS_DOF[name])):
                    per_sample = step["a" + stat]
                    bounds = consistency.chi2_bounds(n_ok, dof, probability)
                    entry["a" + stat] = float(np.mean(per_sample[in_window]))
                    entry[stat + "_bounds"] = list(bounds)
                    entry[stat + "_dof"] = dof
                    entry["a" + stat + "_fraction_inside"] = consistency.fraction_inside(
                        per_sample[in_window], bounds
                    )
            else:
                for stat in ("nees", "nis"):
                    entry["a" + stat], entry[stat + "_bounds"] = None, None
            if name == "nd":
                lam_ok = run["lam_rmse"][ok]
                rec = run["lam_recovery_time"][ok]
                entry["lam_rmse_mean"] = float(np.mean(lam_ok)) if lam_ok.size else None
                entry["lam_recovery_time_median"] = (
                    float(np.nanmedian(rec)) if np.isfinite(rec).any() else None
                )
                entry["lam_recovered_fraction"] = (
                    float(np.isfinite(rec).mean()) if rec.size else None
                )
            out[name] = entry
        return out


@dataclasses.dataclass(frozen=True)
class _Static:
    """Everything that shapes the compiled program (hashable: the executable cache key)."""

    estimators: tuple
    per_run_sim: bool
    rate: float
    duration: float
    window: tuple
    band: tuple
    keep: bool
    nd_options: FilterOptions
    ls_options: FilterOptions
    lam_tolerance: float
    rtol: float
    atol: float
    max_steps: int
    R0: tuple


def _run_one(static: _Static, traj, e, seed, models):
    """All metrics of one run (one trajectory, one offset, one noise seed)."""
    ts = traj.ts
    z = sample_sensors(traj, key=jax.random.key(seed), R0=np.asarray(static.R0))
    truth = truth_of(traj)
    mask = window_mask(ts, static.window)
    band = jnp.asarray(static.band, float)
    nan = jnp.full((), jnp.nan)
    out, traj_out = {}, {}
    for name in static.estimators:
        if name == "kinematic":
            run = run_kinematic(traj, z)
            nees_t = nis_t = jnp.full(ts.shape, jnp.nan)
        elif name == "ls":
            run = run_ls(traj, z, e, model=models["ls"], options=static.ls_options)
            res = run.result
            est = res.x[:, jnp.asarray(_LS_NEES_STATES)]
            tru = jnp.concatenate([traj.states[:, :5], traj.forces], axis=-1)
            P = consistency.select_covariance(res.P, _LS_NEES_STATES)
            nees_t, nis_t = consistency.nees(est - tru, P), res.nis
        else:
            run = run_nd(traj, z, e, model=models["nd"], options=static.nd_options)
            res = run.result
            tru = jnp.concatenate(
                [traj.states[:, jnp.asarray(_ND_TRUTH_FROM_PLANT)], traj.lam[:, None]], axis=-1
            )
            nees_t, nis_t = consistency.nees(res.x - tru, res.P), res.nis
        err = run.estimate - truth
        reported = jnp.asarray([q in REPORTED[name] for q in ESTIMATE_NAMES])
        finite = jnp.all(jnp.where(reported[None, :], jnp.isfinite(run.estimate), True))
        w = mask.astype(float)
        if name == "nd":
            lam_rmse = consistency.tracking_rmse(run.lam, traj.lam, mask)
            lam_rec = consistency.friction_recovery_time(
                ts, run.lam, traj.lam, tolerance=static.lam_tolerance
            )
        else:
            lam_rmse = lam_rec = nan
        if run.result is None:
            div_time = nan
        else:
            index = run.result.diverged_index
            div_time = jnp.where(run.diverged, ts[jnp.minimum(index, ts.shape[0] - 1)], jnp.nan)
        out[name] = {
            "rmse": jnp.where(reported, rmse(run.estimate, truth, mask), jnp.nan),
            "nees_mean": jnp.sum(w * nees_t) / jnp.sum(w),
            "nis_mean": jnp.sum(w * nis_t) / jnp.sum(w),
            "diverged": jnp.asarray(run.diverged),
            "diverged_time": div_time,
            "converge_time": jnp.where(
                reported, consistency.time_to_converge(ts, err, band), jnp.nan
            ),
            "lam_rmse": lam_rmse,
            "lam_recovery_time": lam_rec,
            "nonfinite": ~finite,
        }
        traj_out[name] = {"nees": nees_t, "nis": nis_t, "err": err, "estimate": run.estimate,
                          "std": run.std, "lam": run.lam}  # fmt: skip
    return out, traj_out, truth, traj.lam


def _local_program(static: _Static, shared, batch):
    """The per-device work on its block of runs: simulate, estimate, reduce.

    `shared` (design models, and the plant when it is the same for all runs) is baked into
    the executable as constants: XLA then folds the many zeros and ones of the models'
    Jacobians, which compiles about 2.5x faster than passing them as arguments.
    """
    ts = sample_times(static.rate, static.duration)
    sim_kwargs = dict(ts=ts, rtol=static.rtol, atol=static.atol, max_steps=static.max_steps,
                      record_steps=False)  # fmt: skip

    def sim(vehicle, tire, maneuver, vx0):
        return simulate(vehicle, tire, maneuver, initial_state(vx0, vehicle), **sim_kwargs)

    if static.per_run_sim:
        trajs = jax.vmap(sim)(batch["vehicle"], batch["tire"], batch["maneuver"], batch["vx0"])
        traj_axis = 0
    else:
        trajs = sim(shared["vehicle"], shared["tire"], shared["maneuver"], shared["vx0"])
        traj_axis = None
    per_run, per_time, truth, truth_lam = jax.vmap(
        functools.partial(_run_one, static, models=shared["models"]), in_axes=(traj_axis, 0, 0)
    )(trajs, batch["e"], batch["seed"])
    valid = batch["valid"]
    sums = {}
    for name in static.estimators:
        ok = valid & ~per_run[name]["diverged"]
        w = ok.astype(float)

        def total(a, w=w, ok=ok):
            # Runs that are padding or diverged are excluded (and their NaNs with them).
            a = jnp.where(ok.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0)
            return jnp.tensordot(w, a, axes=1)[None]

        err = per_time[name]["err"]
        sums[name] = {
            "nees": total(per_time[name]["nees"]),
            "nis": total(per_time[name]["nis"]),
            "err": total(err),
            "err_sq": total(err * err),
            "runs_ok": jnp.sum(w)[None],
        }
    result = {"per_run": per_run, "sums": sums}
    if static.keep:
        result["traj"] = {
            "truth": truth,
            "truth_lam": truth_lam,
            **{n: {k: per_time[n][k] for k in ("estimate", "std", "lam")}
               for n in static.estimators},
        }  # fmt: skip
    return result


_EXECUTABLES: dict = {}


def _signature(tree, *, values: bool = False):
    leaves, treedef = jax.tree.flatten(tree)
    arrays = [np.asarray(x) for x in leaves]
    return treedef, tuple((a.shape, a.dtype.str, a.tobytes() if values else None) for a in arrays)


def _executable(static, mesh, shared, batch):
    """The compiled chunk program for this configuration, constants, mesh and chunk shape.

    Cached: every chunk of a batch, and later batches of the same configuration and chunk
    shape, reuse one executable.
    """
    key = (static, tuple(d.id for d in mesh.devices.flat), _signature(shared, values=True),
           _signature(batch))  # fmt: skip
    if key in _EXECUTABLES:
        return _EXECUTABLES[key], 0.0
    program = jax.shard_map(
        lambda batch: _local_program(static, shared, batch),
        mesh=mesh,
        in_specs=(P("batch"),),
        out_specs=P("batch"),
        check_vma=False,
    )
    start = time.perf_counter()
    compiled = jax.jit(program).lower(batch).compile()
    _EXECUTABLES[key] = compiled
    return compiled, time.perf_counter() - start


def _resolve_devices(devices) -> list:
    available = jax.devices()
    if devices is None:
        return list(available)
    if isinstance(devices, int | np.integer):
        if devices < 1:
            raise ValueError(f"devices must be >= 1, got {devices}.")
        if devices > len(available):
            hint = (
                " On CPU, call jax.config.update('jax_num_cpu_devices', K) before JAX "
                "initialises its backend (`vke montecarlo --devices K` does), or set "
                "XLA_FLAGS=--xla_force_host_platform_device_count=K."
                if available[0].platform == "cpu"
                else ""
            )
            raise ValueError(
                f"{devices} devices were requested but JAX sees only {len(available)} "
                f"({available[0].platform}).{hint}"
            )
        return list(available[:devices])
    devices = list(devices)
    if not devices:
        raise ValueError("devices must not be an empty list.")
    return devices


def _as_float_tree(tree):
    return jax.tree.map(lambda leaf: np.asarray(leaf, float), tree)


def _draw(module, rel_std: dict, what: str, key, index: int, runs: int):
    """`module` (leaves batched over runs) with each named leaf times (1 + std n)."""
    fields = {f.name for f in dataclasses.fields(module)}
    for i, (name, std) in enumerate(sorted(rel_std.items())):
        if name not in fields:
            raise ValueError(
                f"Dispersion.{what} names {name!r}, which is not a field of "
                f"{type(module).__name__}; fields: {sorted(fields)}."
            )
        if not (np.isfinite(std) and std >= 0):
            raise ValueError(f"Dispersion.{what}[{name!r}] must be a finite std >= 0, got {std}.")
        nominal = np.asarray(getattr(module, name), float)
        if nominal.shape != (runs,):
            raise ValueError(
                f"Dispersion.{what}[{name!r}]: only scalar leaves can be dispersed, "
                f"{name} has shape {nominal.shape}."
            )
        noise = np.asarray(
            jax.random.normal(jax.random.fold_in(key, 1000 * index + i), (runs,)), float
        )
        value = nominal * (1.0 + std * noise)
        bad = value <= 0 if name in _STRICTLY_POSITIVE else value < 0
        if name == "Kb":
            bad = bad | (value > 1)
        if np.any(bad):
            j = int(np.argmax(bad))
            raise ValueError(
                f"Dispersion.{what}[{name!r}] = {std} draws {name} = {value[j]:.4g} in run {j}, "
                f"outside its physical range; use a smaller relative std."
            )
        module = eqx.tree_at(lambda m, name=name: getattr(m, name), module, value)
    return module


def _broadcast(tree, runs: int, batched_tree: bool = False):
    if batched_tree:
        return _as_float_tree(tree)
    return jax.tree.map(lambda a: np.broadcast_to(a, (runs, *np.shape(a))).copy(),
                        _as_float_tree(tree))  # fmt: skip


def _batched_leaves_ok(tree, runs: int, name: str) -> None:
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        shape = np.shape(leaf)
        if not shape or shape[0] != runs:
            raise ValueError(
                f"with batched_maneuver=True every numeric leaf of the manoeuvre needs a "
                f"leading batch axis of {runs} runs; {name}{jax.tree_util.keystr(path)} has "
                f"shape {shape}."
            )


def monte_carlo(
    offsets: Sequence[RealLike] | ArrayLike,
    seeds: Sequence[int] | ArrayLike | None = None,
    *,
    estimators: Sequence[str] = ("nd",),
    maneuver: AbstractManeuver | None = None,
    batched_maneuver: bool = False,
    vehicle: VehicleParams | None = None,
    tire: BurckhardtParams | None = None,
    vx0: RealLike | Sequence[RealLike] | ArrayLike = 25.0,
    dispersion: Dispersion | None = None,
    key: PRNGKeyArray | None = None,
    nd_model: NonlinearDeterministicModel | None = None,
    ls_model: LinearStochasticModel | None = None,
    nd_options: FilterOptions | None = None,
    ls_options: FilterOptions | None = None,
    R0: tuple | ArrayLike = DEFAULT_R0,
    rate: RealLike = 1000.0,
    duration: RealLike = 3.0,
    window: tuple[RealLike, RealLike] = WINDOW,
    converge_band: dict | None = None,
    lam_tolerance: RealLike = 0.1,
    chunk_size: int | None = None,
    devices: int | Sequence | None = None,
    keep: int = 0,
    progress: bool = True,
    rtol: RealLike = 1e-8,
    atol: RealLike = 1e-8,
    max_steps: int = 16384,
) -> MonteCarloResult:
    """Run a batch of simulations and estimators; return per-run metrics.

    Run i has offset `offsets[i]` (the filters' prior x0 = [vx0 - e, e, e, ...]), sensor
    noise from `jax.random.key(seeds[i])`, and (with a dispersion) its own vehicle, tire,
    manoeuvre scalars and initial speed. All inputs are checked before anything compiles.

    Args:
        offsets: (B,) initial offsets e [m/s, m/s, rad/s], B >= 1.
        seeds: (B,) non-negative integer noise seeds (default 0, ..., B-1).
        estimators: any of "kinematic", "ls", "nd".
        maneuver: the manoeuvre (default `ThesisManeuver()`); with `batched_maneuver`
            every numeric leaf has a leading axis of B (one manoeuvre per run).
        vehicle, tire: true plant parameters (defaults: the thesis').
        vx0: true initial speed [m/s], scalar or (B,).
        dispersion: per-run relative parameter variations, drawn from `key`.
        key: PRNG key for the dispersion draws (required with a dispersion).
        nd_model, ls_model: design models (defaults: `default_nd_model()`, thesis LS).
        nd_options, ls_options: filter options (defaults: `DEFAULT_ND_OPTIONS`,
            `FilterOptions()`); full covariances are switched on for the NEES and
            checkpointing off (forward runs only).
        R0: sensor noise covariance ((5,) diagonal or (5, 5)).
        rate: sensor rate [Hz]. duration: run length [s].
        window: [t0, t1] of the RMSE and consistency averages [s].
        converge_band: {quantity: half-width} overriding `CONVERGE_BAND`.
        lam_tolerance: relative band of the lambda-recovery time (0.1 = 10%).
        chunk_size: runs per chunk (rounded up to a multiple of the device count; default
            `DEFAULT_CHUNK` per device, or the whole batch if smaller).
        devices: a device count (the first K of `jax.devices()`), a list of devices, or
            None for all.
        keep: return full trajectories for the first `keep` runs.
        progress: show a tqdm progress bar over chunks.
        rtol, atol, max_steps: plant solver settings (see `simulate`).

    Returns:
        A `MonteCarloResult`.

    Raises:
        ValueError: an empty batch, unknown estimators, offsets or dispersions that put an
            initial speed at or below `MIN_SPEED`, more devices than exist, bad chunk size.
    """
    wall_start = time.perf_counter()
    # ---- validation: everything a user can get wrong, before any compile ----
    estimators = tuple(estimators)
    unknown = [n for n in estimators if n not in ESTIMATORS]
    if unknown or not estimators:
        raise ValueError(
            f"unknown estimator(s) {unknown}; choose from {list(ESTIMATORS)}."
            if unknown
            else f"give at least one estimator from {list(ESTIMATORS)}."
        )
    if len(set(estimators)) != len(estimators):
        raise ValueError(f"estimators must not repeat, got {list(estimators)}.")
    e = np.asarray(offsets, float)
    if e.ndim != 1:
        raise ValueError(f"offsets must be a 1-D array of per-run offsets, got shape {e.shape}.")
    runs = int(e.shape[0])
    if runs == 0:
        raise ValueError("the batch is empty: give at least one offset (one run).")
    if not np.all(np.isfinite(e)):
        raise ValueError("offsets contain NaN or inf.")
    if seeds is None:
        seed = np.arange(runs, dtype=np.int64)
    else:
        seed = np.asarray(seeds)
        if seed.shape != (runs,):
            raise ValueError(f"seeds must have shape ({runs},) like offsets, got {seed.shape}.")
        if not np.issubdtype(seed.dtype, np.integer) or np.any(seed < 0):
            raise ValueError("seeds must be non-negative integers.")
        seed = seed.astype(np.int64)
    devs = _resolve_devices(devices)
    n_dev = len(devs)
    if chunk_size is None:
        chunk = min(DEFAULT_CHUNK * n_dev, -(-runs // n_dev) * n_dev)
    else:
        if not (isinstance(chunk_size, int | np.integer) and chunk_size >= 1):
            raise ValueError(f"chunk_size must be an int >= 1, got {chunk_size!r}.")
        chunk = -(-int(chunk_size) // n_dev) * n_dev
    if not (isinstance(keep, int | np.integer) and keep >= 0):
        raise ValueError(f"keep must be an int >= 0, got {keep!r}.")
    keep = min(int(keep), runs)
    if not (window[0] < window[1]):
        raise ValueError(f"window must be (t0, t1) with t0 < t1, got {window}.")
    ts = sample_times(rate, duration)
    if not np.any((np.asarray(ts) >= window[0]) & (np.asarray(ts) <= window[1])):
        raise ValueError(f"window {window} contains no sample of the {duration} s run.")
    if not 0 < lam_tolerance:
        raise ValueError(f"lam_tolerance must be > 0, got {lam_tolerance}.")
    R0_matrix = as_covariance(R0, 5, "R0")
    bands = dict(CONVERGE_BAND)
    for q, v in (converge_band or {}).items():
        if q not in bands:
            raise ValueError(f"converge_band: unknown quantity {q!r}; use {list(bands)}.")
        bands[q] = float(v)

    maneuver = ThesisManeuver() if maneuver is None else maneuver
    vehicle = VehicleParams() if vehicle is None else vehicle
    tire = BurckhardtParams() if tire is None else tire
    if batched_maneuver:
        _batched_leaves_ok(maneuver, runs, "maneuver")
    v0 = np.broadcast_to(np.asarray(vx0, float), (runs,)) if np.ndim(vx0) == 0 else None
    if v0 is None:
        v0 = np.asarray(vx0, float)
        if v0.shape != (runs,):
            raise ValueError(f"vx0 must be a scalar or shape ({runs},), got {v0.shape}.")
    dispersion = Dispersion() if dispersion is None else dispersion
    dispersed = bool(dispersion.vehicle or dispersion.tire or dispersion.maneuver
                     or dispersion.vx0)  # fmt: skip
    if dispersed and key is None:
        raise ValueError("a dispersion needs a PRNG key: monte_carlo(..., key=jax.random.key(0)).")
    per_run_sim = dispersed or batched_maneuver or bool(np.ndim(vx0))
    if per_run_sim:
        vehicle_b = _draw(_broadcast(vehicle, runs), dispersion.vehicle, "vehicle", key, 0, runs)
        tire_b = _draw(_broadcast(tire, runs), dispersion.tire, "tire", key, 1, runs)
        maneuver_b = _draw(_broadcast(maneuver, runs, batched_maneuver), dispersion.maneuver,
                           "maneuver", key, 2, runs)  # fmt: skip
        if dispersion.vx0:
            if not (np.isfinite(dispersion.vx0) and dispersion.vx0 >= 0):
                raise ValueError(f"Dispersion.vx0 must be a finite std >= 0, got {dispersion.vx0}.")
            noise = np.asarray(jax.random.normal(jax.random.fold_in(key, 3000), (runs,)), float)
            v0 = v0 * (1.0 + dispersion.vx0 * noise)
    if np.any(v0 <= MIN_SPEED):
        j = int(np.argmax(v0 <= MIN_SPEED))
        raise ValueError(
            f"run {j} starts at vx0 = {v0[j]:.4g} m/s <= MIN_SPEED = {MIN_SPEED} m/s (the slips "
            "are undefined at low speed); raise vx0 or reduce Dispersion.vx0."
        )
    prior = v0 - e
    if any(n != "kinematic" for n in estimators):
        if np.any(prior <= MIN_SPEED):
            j = int(np.argmax(prior <= MIN_SPEED))
            raise ValueError(
                f"offset e = {e[j]:.4g} in run {j} puts the filters' initial speed vx0 - e = "
                f"{prior[j]:.4g} m/s at or below MIN_SPEED = {MIN_SPEED} m/s; use offsets "
                f"e < vx0 - {MIN_SPEED}."
            )

    # ---- the program's data ----
    nd_options = DEFAULT_ND_OPTIONS if nd_options is None else nd_options
    ls_options = FilterOptions() if ls_options is None else ls_options
    static = _Static(
        estimators=estimators,
        per_run_sim=per_run_sim,
        rate=float(rate),
        duration=float(duration),
        window=(float(window[0]), float(window[1])),
        band=tuple(bands[q] for q in ESTIMATE_NAMES),
        keep=keep > 0,
        # Full covariances for the NEES; no checkpointing: nothing is differentiated here,
        # and without it the program compiles ~10% and runs ~30% faster.
        nd_options=dataclasses.replace(nd_options, full_covariance=True, checkpoint=False),
        ls_options=dataclasses.replace(ls_options, full_covariance=True, checkpoint=False),
        lam_tolerance=float(lam_tolerance),
        rtol=float(rtol),
        atol=float(atol),
        max_steps=int(max_steps),
        R0=tuple(map(tuple, np.asarray(R0_matrix).tolist())),
    )
    models = {}
    if "nd" in estimators:
        models["nd"] = default_nd_model() if nd_model is None else nd_model
    if "ls" in estimators:
        models["ls"] = LinearStochasticModel() if ls_model is None else ls_model
    shared = {"models": _as_float_tree(models)}
    batch_all = {"e": e, "seed": seed}
    if per_run_sim:
        batch_all.update(vehicle=_as_float_tree(vehicle_b), tire=_as_float_tree(tire_b),
                         maneuver=_as_float_tree(maneuver_b), vx0=v0)  # fmt: skip
    else:
        shared.update(vehicle=_as_float_tree(vehicle), tire=_as_float_tree(tire),
                      maneuver=_as_float_tree(maneuver), vx0=np.asarray(v0[0]))  # fmt: skip

    mesh = Mesh(np.asarray(devs), ("batch",))
    split = NamedSharding(mesh, P("batch"))
    n_chunks = -(-runs // chunk)

    def chunk_batch(c):
        idx = np.arange(c * chunk, (c + 1) * chunk)
        valid = idx < runs
        idx = np.minimum(idx, runs - 1)
        batch = jax.tree.map(lambda a: a[idx], batch_all)
        batch["valid"] = valid
        return jax.device_put(batch, split), valid

    first, first_valid = chunk_batch(0)
    compiled, compile_s = _executable(static, mesh, shared, first)

    from tqdm.auto import tqdm

    run_start = time.perf_counter()
    per_run_parts = {n: [] for n in estimators}
    sums = None
    kept = None
    pending = (compiled(first), first_valid)
    bar = tqdm(total=n_chunks, disable=not progress, desc="monte carlo", unit="chunk")
    for c in range(n_chunks):
        out, valid = pending
        if c + 1 < n_chunks:  # dispatch the next chunk before reading this one back
            nxt, nvalid = chunk_batch(c + 1)
            pending = (compiled(nxt), nvalid)
        out = jax.device_get(out)
        for n in estimators:
            per_run_parts[n].append({k: np.asarray(v)[valid] for k, v in out["per_run"][n].items()})
        chunk_sums = jax.tree.map(lambda a: np.sum(a, axis=0), out["sums"])
        sums = chunk_sums if sums is None else jax.tree.map(np.add, sums, chunk_sums)
        if keep and c * chunk < keep:
            take = min(keep - c * chunk, chunk)
            part = jax.tree.map(lambda a, take=take: np.asarray(a)[:take], out["traj"])
            kept = (
                part
                if kept is None
                else jax.tree.map(lambda a, b: np.concatenate([a, b]), kept, part)
            )
        bar.update(1)
    bar.close()
    run_s = time.perf_counter() - run_start

    per_run = {n: {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
               for n, parts in per_run_parts.items()}  # fmt: skip
    per_step = {}
    for n in estimators:
        s = sums[n]
        count = float(s["runs_ok"])
        denom = count if count > 0 else np.nan
        mean = s["err"] / denom
        var = np.maximum(s["err_sq"] / denom - mean**2, 0.0)
        per_step[n] = {
            "anees": s["nees"] / denom,
            "anis": s["nis"] / denom,
            "runs_ok": int(round(count)),
            "err_mean": mean,
            "err_std": np.sqrt(var),
        }
    return MonteCarloResult(
        offsets=e,
        seeds=seed,
        vx0=np.asarray(v0, float),
        ts=np.asarray(ts),
        window=static.window,
        estimators=estimators,
        per_run=per_run,
        per_step=per_step,
        kept=kept,
        devices=n_dev,
        chunk_size=chunk,
        compile_s=compile_s,
        run_s=run_s,
        wall_s=time.perf_counter() - wall_start,
    )
