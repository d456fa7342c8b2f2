"""The compiled chunk program: simulate, sample the sensors, estimate, reduce; its cache.

`ProgramConfig` is everything that shapes the program (static and hashable: the estimators'
static parts among it); the estimators' arrays (design models) and, when nothing about the
plant varies between runs, the common plant are the shared constants. `executable` builds
(and caches) the sharded, compiled program for a configuration, shared constants, mesh and
chunk shape.
"""

import collections
import dataclasses
import functools
import hashlib
import time
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from ..._constants import ESTIMATE_NAMES
from ...estimators import AbstractEstimator, for_forward_runs, truth_of
from ...evaluation import consistency
from ...evaluation.metrics import rmse, window_mask
from ...vehicle.plant import initial_state, sample_times, simulate
from ...vehicle.sensors import sample_sensors
from .result import BlockMeans, KeptRun, KeptRuns, RunMetrics

# Compiled executables kept for reuse (least recently used dropped first): a batch reuses
# one for all its chunks, and later batches of the same configuration reuse it too.
CACHE_SIZE = 8


@dataclasses.dataclass(frozen=True)
class ProgramConfig:
    """Everything that shapes the compiled program (hashable: part of the cache key).

    Attributes:
        estimators: the estimators' static parts (`eqx.partition(ests, eqx.is_array)[1]`).
        per_run_sim: simulate every run (else once per chunk and device).
        rate [Hz], duration [s], window [s]: the sample grid and the averaging window.
        band: convergence half-widths in `ESTIMATE_NAMES` order. keep: return trajectories.
        lam_tolerance: relative band of the lambda-recovery time.
        rtol, atol, max_steps: plant solver settings. R0: (5, 5) sensor covariance as tuples.
    """

    estimators: tuple
    per_run_sim: bool
    rate: float
    duration: float
    window: tuple
    band: tuple
    keep: bool
    lam_tolerance: float
    rtol: float
    atol: float
    max_steps: int
    R0: tuple


class _Series(NamedTuple):
    """Per-sample series of one run and estimator (reduced over runs, or kept)."""

    nees: jax.Array
    nis: jax.Array
    err: jax.Array
    estimate: jax.Array
    std: jax.Array
    lam: jax.Array


class ChunkOutput(NamedTuple):
    """What one chunk's program returns (leading axes: runs, or devices for the blocks).

    Attributes:
        per_run: {name: `RunMetrics`} (chunk,). blocks: {name: `BlockMeans`} (devices,).
        kept: `KeptRuns` (chunk,) or None.
        plant_ok, plant_result: (chunk,) each run's plant solve succeeded, and diffrax's
            result code (the program raises nothing: the host checks these flags, so the
            executable holds no host callback and the persistent cache can keep it).
    """

    per_run: dict
    blocks: dict
    kept: KeptRuns | None
    plant_ok: jax.Array
    plant_result: jax.Array


def program_estimators(estimators: tuple[AbstractEstimator, ...]) -> tuple:
    """The estimators as the program runs them.

    No estimator's step is checkpointed (`for_forward_runs`, the smoothed estimators'
    included): nothing is differentiated here, where a checkpoint only costs tracing time.
    The filters compute their NEES inside the run (`_run_one`), so they keep no (T, n, n)
    covariance series (keeping it cost the ND pipeline 8% of its run time at 3 s, 18% at 6 s).
    The design models' float leaves (arrays and Python floats) become float64 NumPy arrays,
    which fold into the executable as constants; integer and boolean leaves (iteration
    counts, switches) stay as they are, for the Python code that reads them.
    """
    out = []
    for est in estimators:
        est = for_forward_runs(est)
        if est.model is not None:
            est = est.replace(model=jax.tree.map(_as_float, est.model))
        out.append(est)
    return tuple(out)


def _as_float(leaf):
    if isinstance(leaf, bool | int | np.integer | np.bool_):
        return leaf
    a = np.asarray(leaf)
    return np.asarray(a, float) if np.issubdtype(a.dtype, np.floating) else leaf


def _run_one(config: ProgramConfig, estimators, traj, e, seed):
    """All metrics of one run (one trajectory, one offset, one noise seed)."""
    ts = traj.ts
    z = sample_sensors(traj, key=jax.random.key(seed), R0=np.asarray(config.R0))
    truth = truth_of(traj)
    mask = window_mask(ts, config.window)
    w = mask.astype(float)
    band = jnp.asarray(config.band, float)
    nan = jnp.full((), jnp.nan)
    metrics, series = {}, {}
    for est in estimators:
        run = est.run_record(traj, z, e, nees=True)
        nees_t, nis_t = consistency.nees_nis_series(est, run, traj)
        err = run.estimate - truth
        reported = jnp.asarray([q in est.reported for q in ESTIMATE_NAMES])
        finite = jnp.all(jnp.where(reported[None, :], jnp.isfinite(run.estimate), True))
        if est.has_lambda:
            lam_rmse = consistency.tracking_rmse(run.lam, traj.lam, mask)
            lam_rec = consistency.friction_recovery_time(
                ts, run.lam, traj.lam, tolerance=config.lam_tolerance
            )
        else:
            lam_rmse = lam_rec = nan
        if run.result is None:
            div_time = nan
        else:
            index = run.result.diverged_index
            div_time = jnp.where(run.diverged, ts[jnp.minimum(index, ts.shape[0] - 1)], jnp.nan)
        # Coverage sums over the window (3 x 8 numbers a run, no per-sample series kept).
        covered, z2, counted = consistency.coverage_sums(
            jnp.concatenate([err, (run.lam - traj.lam)[:, None]], axis=-1),
            jnp.concatenate([run.std, run.lam_std[:, None]], axis=-1),
            mask,
        )
        metrics[est.name] = RunMetrics(
            rmse=jnp.where(reported, rmse(run.estimate, truth, mask), jnp.nan),
            nees_mean=jnp.sum(w * nees_t) / jnp.sum(w),
            nis_mean=jnp.sum(w * nis_t) / jnp.sum(w),
            diverged=jnp.asarray(run.diverged),
            diverged_time=div_time,
            converge_time=jnp.where(reported, consistency.time_to_converge(ts, err, band), jnp.nan),
            lam_rmse=lam_rmse,
            lam_recovery_time=lam_rec,
            nonfinite=~finite,
            covered=covered,
            z2_sum=z2,
            counted=counted,
        )
        series[est.name] = _Series(nees_t, nis_t, err, run.estimate, run.std, run.lam)
    return metrics, series, truth, traj.lam


def _block_means(series: _Series, ok: jax.Array) -> BlockMeans:
    """Per-sample means over this device's good runs (`ok`), with their count."""

    def mean(a):
        # average_over_runs reduces (N, T); the error's quantities ride along flattened.
        flat = consistency.average_over_runs(a.reshape(a.shape[0], -1), ok)
        return flat.reshape(a.shape[1:])[None]

    return BlockMeans(nees=mean(series.nees), nis=mean(series.nis), err=mean(series.err),
                      err_sq=mean(series.err * series.err),
                      runs_ok=jnp.sum(ok.astype(float))[None])  # fmt: skip


def _local_program(config: ProgramConfig, shared, batch) -> ChunkOutput:
    """The per-device work on its block of runs: simulate, estimate, reduce.

    `shared` (the estimators' arrays, and the plant when it is the same for all runs) is
    baked into the executable as constants: XLA then folds the many zeros and ones of the
    models' Jacobians (see `executable`).
    """
    estimators = eqx.combine(shared["estimators"], config.estimators)
    ts = sample_times(config.rate, config.duration)
    sim_kwargs = dict(ts=ts, rtol=config.rtol, atol=config.atol, max_steps=config.max_steps,
                      record_steps=False, throw=False)  # fmt: skip

    def sim(vehicle, tire, maneuver, vx0):
        return simulate(vehicle, tire, maneuver, initial_state(vx0, vehicle), **sim_kwargs)

    if config.per_run_sim:
        trajs = jax.vmap(sim)(batch["vehicle"], batch["tire"], batch["maneuver"], batch["vx0"])
        traj_axis = 0
    else:
        trajs = sim(shared["vehicle"], shared["tire"], shared["maneuver"], shared["vx0"])
        traj_axis = None
    per_run, series, truth, truth_lam = jax.vmap(
        functools.partial(_run_one, config, estimators), in_axes=(traj_axis, 0, 0)
    )(trajs, batch["e"], batch["seed"])
    # Padding runs and diverged runs are left out of the per-sample means (NaNs with them).
    blocks = {name: _block_means(s, batch["valid"] & ~per_run[name].diverged)
              for name, s in series.items()}  # fmt: skip
    kept = None
    if config.keep:
        runs = {n: KeptRun(s.estimate, s.std, s.lam) for n, s in series.items()}
        kept = KeptRuns(truth=truth, truth_lam=truth_lam, runs=runs)
    runs_shape = batch["e"].shape
    return ChunkOutput(
        per_run=per_run, blocks=blocks, kept=kept,
        plant_ok=jnp.broadcast_to(trajs.stats.success, runs_shape),
        plant_result=jnp.broadcast_to(trajs.stats.result, runs_shape),
    )  # fmt: skip


def fingerprint(tree) -> str:
    """A SHA-1 of a tree's structure, shapes, dtypes and values (computed once per batch)."""
    leaves, treedef = jax.tree.flatten(tree)
    digest = hashlib.sha1(str(treedef).encode())
    for leaf in leaves:
        a = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{a.shape}{a.dtype.str}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def _shapes(tree):
    leaves, treedef = jax.tree.flatten(tree)
    # The dtype without reading the values (a multi-process array has no local copy of them).
    dtypes = (np.dtype(x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype) for x in leaves)
    return treedef, tuple((np.shape(x), d.str) for x, d in zip(leaves, dtypes, strict=True))


_EXECUTABLES: collections.OrderedDict = collections.OrderedDict()


def executable(config: ProgramConfig, mesh: Mesh, shared, batch) -> tuple:
    """The compiled chunk program and its compile time [s] (0.0 when it came from the cache).

    The shared data are baked into the executable as constants rather than passed as
    arguments: XLA folds the models' constant Jacobian entries. Measured on `vke montecarlo
    --runs 64 --estimators nd,ls,kinematic` (2 busy CPU cores, A/B/A/B): 28-50 s to compile
    with constants, 56-57 s with arguments, and the arguments also move the last bits of the
    ND/LS results (1.5e-12 relative). Constants must still tell executables apart, so the
    cache key holds a content fingerprint of the shared data (a SHA-1, computed once per
    batch) besides the configuration, the devices and the chunk's treedef, shapes and dtypes;
    the chunk's values are never part of it. At most `CACHE_SIZE` executables stay.

    Args:
        config: the `ProgramConfig`. mesh: the 1-D "batch" mesh.
        shared: {"estimators": the estimators' arrays, and the common plant}.
        batch: one chunk's inputs, placed on the mesh (leading axis: runs).
    """
    key = (config, tuple(d.id for d in mesh.devices.flat), fingerprint(shared), _shapes(batch))
    if key in _EXECUTABLES:
        _EXECUTABLES.move_to_end(key)
        return _EXECUTABLES[key], 0.0

    def monte_carlo_chunk(batch):  # names the compiled module (jit_monte_carlo_chunk)
        return _local_program(config, shared, batch)

    program = jax.shard_map(
        monte_carlo_chunk,
        mesh=mesh,
        in_specs=(P("batch"),),
        out_specs=P("batch"),
        check_vma=False,
    )
    start = time.perf_counter()
    compiled = jax.jit(program).lower(batch).compile()
    _EXECUTABLES[key] = compiled
    while len(_EXECUTABLES) > CACHE_SIZE:
        _EXECUTABLES.popitem(last=False)
    return compiled, time.perf_counter() - start
