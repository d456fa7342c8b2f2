"""`monte_carlo`: check the batch, build the program, run it chunk by chunk, reduce."""

import time
from collections.abc import Sequence

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ..._constants import WINDOW
from ..._types import ArrayLike, PRNGKeyArray, RealLike
from ...estimators import AbstractEstimator, get_estimators
from ...vehicle.maneuvers import AbstractManeuver
from ...vehicle.params import DEFAULT_R0, BurckhardtParams, VehicleParams
from ...vehicle.plant import sample_times
from . import batch as _batch
from .batch import Batch, Dispersion
from .program import ProgramConfig, executable, program_estimators
from .result import MonteCarloResult, pool_blocks


def monte_carlo(
    offsets: Sequence[RealLike] | ArrayLike,
    seeds: Sequence[int] | ArrayLike | None = None,
    *,
    estimators: Sequence[str | AbstractEstimator] = ("nd",),
    maneuver: AbstractManeuver | None = None,
    batched_maneuver: bool = False,
    vehicle: VehicleParams | None = None,
    tire: BurckhardtParams | None = None,
    vx0: RealLike | Sequence[RealLike] | ArrayLike = 25.0,
    dispersion: Dispersion | None = None,
    key: PRNGKeyArray | None = None,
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
        estimators: estimator objects or registry names (`estimator_names()`), e.g.
            ("kinematic", "ls", "nd") or `get_estimator("nd").replace(model=..., options=...)`
            for other design models or filter options. Filter estimators run with full
            covariances (for the NEES) and without checkpointing (forward runs only).
        maneuver: the manoeuvre (default `ThesisManeuver()`); with `batched_maneuver`
            every numeric leaf has a leading axis of B (one manoeuvre per run).
        vehicle, tire: true plant parameters (defaults: the thesis').
        vx0: true initial speed [m/s], scalar or (B,).
        dispersion: per-run relative parameter variations, drawn from `key`.
        key: PRNG key for the dispersion draws (required with a dispersion).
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
    ests = get_estimators(estimators)
    e, seed = _batch.check_offsets_seeds(offsets, seeds)
    devs = _batch.resolve_devices(devices)
    chunk = _batch.chunk_length(chunk_size, e.shape[0], len(devs))
    keep, window, R0_matrix, band = _batch.check_settings(
        keep=keep, runs=e.shape[0], window=window, rate=rate, duration=duration,
        lam_tolerance=lam_tolerance, R0=R0, converge_band=converge_band,
    )  # fmt: skip
    batch = _batch.describe_batch(
        e, seed, ests, maneuver=maneuver, batched_maneuver=batched_maneuver, vehicle=vehicle,
        tire=tire, vx0=vx0, dispersion=dispersion, key=key,
    )  # fmt: skip

    arrays, static_parts = eqx.partition(program_estimators(ests), eqx.is_array)
    config = ProgramConfig(
        estimators=static_parts, per_run_sim=batch.per_run_sim, rate=float(rate),
        duration=float(duration), window=window, band=band, keep=keep > 0,
        lam_tolerance=float(lam_tolerance), rtol=float(rtol), atol=float(atol),
        max_steps=int(max_steps), R0=tuple(map(tuple, R0_matrix.tolist())),
    )  # fmt: skip
    shared = {"estimators": arrays} | ({} if batch.per_run_sim else batch.plant)
    result = _run_chunks(config, shared, batch, devs, chunk, keep, progress)
    return MonteCarloResult(
        offsets=e, seeds=seed, vx0=batch.vx0, ts=np.asarray(sample_times(rate, duration)),
        window=window, estimators=ests, **result, devices=len(devs), chunk_size=chunk,
        wall_s=time.perf_counter() - wall_start,
    )  # fmt: skip


def _chunk_inputs(batch: Batch, chunk: int, split: NamedSharding):
    """A function of the chunk index: its inputs placed on the mesh, and its valid mask.

    The last chunk is padded by repeating the last run (masked out of every result).
    """
    inputs = {"e": batch.e, "seed": batch.seed}
    if batch.per_run_sim:
        inputs |= batch.plant

    def chunk_inputs(c: int):
        idx = np.arange(c * chunk, (c + 1) * chunk)
        valid = idx < batch.runs
        idx = np.minimum(idx, batch.runs - 1)
        part = jax.tree.map(lambda a: a[idx], inputs) | {"valid": valid}
        return jax.device_put(part, split), valid

    return chunk_inputs


def _run_chunks(config, shared, batch: Batch, devs, chunk, keep, progress) -> dict:
    """Compile (or reuse) the program and run every chunk; the host side of the reduction.

    Returns:
        {"per_run", "per_step", "kept", "compile_s", "run_s"} of `MonteCarloResult`.
    """
    from tqdm.auto import tqdm

    mesh = Mesh(np.asarray(devs), ("batch",))
    chunk_inputs = _chunk_inputs(batch, chunk, NamedSharding(mesh, P("batch")))
    n_chunks = -(-batch.runs // chunk)
    first, first_valid = chunk_inputs(0)
    compiled, compile_s = executable(config, mesh, shared, first)

    run_start = time.perf_counter()
    per_run, blocks, kept = [], [], []
    pending = (compiled(first), first_valid)
    bar = tqdm(total=n_chunks, disable=not progress, desc="monte carlo", unit="chunk")
    for c in range(n_chunks):
        out, valid = pending
        if c + 1 < n_chunks:  # dispatch the next chunk before reading this one back
            nxt, nvalid = chunk_inputs(c + 1)
            pending = (compiled(nxt), nvalid)
        out = jax.device_get(out)
        per_run.append(jax.tree.map(lambda a, valid=valid: np.asarray(a)[valid], out.per_run))
        blocks.append(out.blocks)
        if keep and c * chunk < keep:
            take = min(keep - c * chunk, chunk)
            kept.append(jax.tree.map(lambda a, take=take: np.asarray(a)[:take], out.kept))
        bar.update(1)
    bar.close()
    run_s = time.perf_counter() - run_start

    def concatenate(parts):
        return jax.tree.map(lambda *a: np.concatenate(a), *parts) if parts else None

    names = list(per_run[0])
    return {
        "per_run": concatenate(per_run),
        "per_step": {n: pool_blocks([b[n] for b in blocks]) for n in names},
        "kept": concatenate(kept),
        "compile_s": compile_s,
        "run_s": run_s,
    }
