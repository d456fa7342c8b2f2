"""`monte_carlo`: check the batch, build the program, run it chunk by chunk, reduce."""

import time
from collections.abc import Sequence

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ..._constants import WINDOW
from ..._solver_stats import failure_message
from ..._types import ArrayLike, PRNGKeyArray, RealLike
from ...estimators import AbstractEstimator, get_estimators
from ...vehicle.maneuvers import AbstractManeuver
from ...vehicle.params import DEFAULT_R0, BurckhardtParams, VehicleParams
from ...vehicle.plant import SPEED_MESSAGE, sample_times
from . import batch as _batch
from . import distributed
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
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> MonteCarloResult:
    """Run a batch of simulations and estimators; return per-run metrics.

    Run i has offset `offsets[i]` (the filters' prior x0 = [vx0 - e, e, e, ...]), sensor
    noise from `jax.random.key(seeds[i])`, and (with a dispersion) its own vehicle, tire,
    manoeuvre scalars and initial speed. All inputs are checked before anything compiles.

    Several processes (one per host) run one batch together when each calls
    `monte_carlo` with the same arguments and its own `process_id` (or after
    `jax.distributed.initialize` of its own): the mesh spans the devices of all processes,
    each runs its share of every chunk, and every process returns the whole result
    (`distributed` says how; write files from process 0 only).

    Args:
        offsets: (B,) initial offsets e [m/s, m/s, rad/s], B >= 1.
        seeds: (B,) non-negative integer noise seeds (default 0, ..., B-1).
        estimators: estimator objects or registry names (`estimator_names()`), e.g.
            ("kinematic", "ls", "nd") or `get_estimator("nd").replace(model=..., options=...)`
            for other design models or filter options. Filter estimators run without
            checkpointing (forward runs only) and compute their NEES inside the run.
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
            None for all (with several processes: every device of every process).
        keep: return full trajectories for the first `keep` runs.
        progress: show a tqdm progress bar over chunks.
        rtol, atol, max_steps: plant solver settings (see `simulate`).
        coordinator: "HOST:PORT" of process 0 (the same in every process), or "auto" for
            `jax.distributed.initialize()` without arguments (SLURM). None: one process, or
            a runtime the caller started. Must come before any other JAX work.
        num_processes, process_id: the number of processes and this one's index in
            [0, num_processes) (with "HOST:PORT").

    Returns:
        A `MonteCarloResult`.

    Raises:
        ValueError: an empty batch, unknown estimators, offsets or dispersions that put an
            initial speed at or below `MIN_SPEED`, more devices than exist, bad chunk size,
            bad distributed arguments or a process without a device.
        RuntimeError: a run's plant solve failed (diffrax's reason, e.g. too few
            `max_steps`), checked on the host after each chunk.
    """
    wall_start = time.perf_counter()
    # First: joining the distributed runtime is only possible before JAX's backend starts.
    distributed.initialize(coordinator, num_processes, process_id)
    ests = get_estimators(estimators)
    e, seed = _batch.check_offsets_seeds(offsets, seeds)
    devs = _batch.resolve_devices(devices)
    distributed.check_devices(devs)
    chunk = _batch.chunk_length(chunk_size, e.shape[0], len(devs))
    keep, window, R0_matrix, band = _batch.check_settings(
        keep=keep, runs=e.shape[0], window=window, rate=rate, duration=duration,
        lam_tolerance=lam_tolerance, R0=R0, converge_band=converge_band,
    )  # fmt: skip
    ests = tuple(est.at_interval(1.0 / float(rate)) for est in ests)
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
        return distributed.place(part, split), valid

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
    bar = tqdm(total=n_chunks, disable=not (progress and distributed.is_writer()),
               desc="monte carlo", unit="chunk")  # fmt: skip
    for c in range(n_chunks):
        out, valid = pending
        if c + 1 < n_chunks:  # dispatch the next chunk before reading this one back
            nxt, nvalid = chunk_inputs(c + 1)
            pending = (compiled(nxt), nvalid)
        out = distributed.gather(out)
        _check_plant(out, valid, c * chunk)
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


def _check_plant(out, valid: np.ndarray, first: int) -> None:
    """Raise RuntimeError when a run's plant solve failed (the program's flags, on the host).

    Args:
        out: the chunk's gathered `ChunkOutput`. valid: (chunk,) the real (unpadded) runs.
        first: the batch index of the chunk's first run.
    """
    bad = valid & ~np.asarray(out.plant_ok)
    if not bad.any():
        return
    j = int(np.argmax(bad))
    code = int(np.asarray(out.plant_result)[j])
    # A failed solve has diffrax's code; a successful one flagged bad started below MIN_SPEED.
    why = failure_message(code) if code else SPEED_MESSAGE
    raise RuntimeError(
        f"the plant's solve failed in {int(bad.sum())} run(s), first in run {first + j}: {why}"
    )
