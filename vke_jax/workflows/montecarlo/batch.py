"""The batch as data: checks of everything a user can get wrong, and the dispersion draws.

`describe_batch` turns the arguments of `monte_carlo` into a `Batch` (per-run offsets,
seeds, initial speeds and, when anything about the plant varies between runs, per-run
vehicle, tire and manoeuvre leaves) and raises a `ValueError` naming the bad input before
anything is compiled.
"""

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np

from ..._checks import as_covariance
from ..._constants import ESTIMATE_NAMES
from ..._types import RealLike
from ...estimators import AbstractEstimator
from ...vehicle.maneuvers import AbstractManeuver, ThesisManeuver
from ...vehicle.params import BurckhardtParams, VehicleParams
from ...vehicle.plant import MIN_SPEED, sample_times

# Half-widths of the convergence bands of [vx, vy, r, Fxf, Fyf, Fxr, Fyr] [m/s, m/s, rad/s, N].
CONVERGE_BAND = {"vx": 0.1, "vy": 0.1, "r": 0.01, "Fxf": 200.0, "Fyf": 200.0, "Fxr": 200.0,
                 "Fyr": 200.0}  # fmt: skip
DEFAULT_CHUNK = 64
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


class Batch(NamedTuple):
    """A checked batch of B runs (NumPy).

    Attributes:
        e: (B,) offsets [m/s, m/s, rad/s]. seed: (B,) int64 noise seeds.
        vx0: (B,) true initial speeds [m/s] (after the dispersion).
        per_run_sim: whether each run has its own plant (else one simulation serves all).
        plant: {"vehicle", "tire", "maneuver", "vx0"} as float trees: leaves with a leading
            axis of B with `per_run_sim`, the common plant otherwise.
    """

    e: np.ndarray
    seed: np.ndarray
    vx0: np.ndarray
    per_run_sim: bool
    plant: dict

    @property
    def runs(self) -> int:
        """The number of runs B."""
        return int(self.e.shape[0])


def check_offsets_seeds(offsets, seeds) -> tuple[np.ndarray, np.ndarray]:
    """(e (B,) float, seed (B,) int64) from the offsets and seeds (default 0..B-1).

    Raises:
        ValueError: not 1-D, empty, non-finite offsets; seeds of another shape or negative.
    """
    e = np.asarray(offsets, float)
    if e.ndim != 1:
        raise ValueError(f"offsets must be a 1-D array of per-run offsets, got shape {e.shape}.")
    runs = int(e.shape[0])
    if runs == 0:
        raise ValueError("the batch is empty: give at least one offset (one run).")
    if not np.all(np.isfinite(e)):
        raise ValueError("offsets contain NaN or inf; give finite offsets e [m/s, m/s, rad/s], "
                         "e.g. 0.1,0.5.")  # fmt: skip
    if seeds is None:
        return e, np.arange(runs, dtype=np.int64)
    seed = np.asarray(seeds)
    if seed.shape != (runs,):
        raise ValueError(f"seeds must have shape ({runs},) like offsets, got {seed.shape}.")
    if not np.issubdtype(seed.dtype, np.integer) or np.any(seed < 0):
        raise ValueError("seeds must be non-negative integers.")
    return e, seed.astype(np.int64)


def chunk_length(chunk_size: int | None, runs: int, n_dev: int) -> int:
    """Runs per chunk: a multiple of the device count (default `DEFAULT_CHUNK` per device,
    or the whole batch rounded up when smaller).

    Raises:
        ValueError: a chunk size that is not an int >= 1.
    """
    if chunk_size is None:
        return min(DEFAULT_CHUNK * n_dev, -(-runs // n_dev) * n_dev)
    if not (isinstance(chunk_size, int | np.integer) and chunk_size >= 1):
        raise ValueError(f"chunk_size must be an int >= 1, got {chunk_size!r}.")
    return -(-int(chunk_size) // n_dev) * n_dev


def check_settings(
    *, keep, runs, window, rate, duration, lam_tolerance, R0, converge_band
) -> tuple[int, tuple[float, float], np.ndarray, tuple[float, ...]]:
    """(keep, window, R0 (5, 5), bands in `ESTIMATE_NAMES` order) from the settings.

    Raises:
        ValueError: a negative keep, an empty or inverted window, lam_tolerance <= 0, a bad
            R0, an unknown quantity in converge_band.
    """
    if not (isinstance(keep, int | np.integer) and keep >= 0):
        raise ValueError(f"keep must be an int >= 0, got {keep!r}.")
    if not (window[0] < window[1]):
        raise ValueError(f"window must be (t0, t1) with t0 < t1, got {window}.")
    ts = np.asarray(sample_times(rate, duration))
    if not np.any((ts >= window[0]) & (ts <= window[1])):
        raise ValueError(f"window {window} contains no sample of the {duration} s run.")
    if not 0 < lam_tolerance:
        raise ValueError(f"lam_tolerance must be > 0, got {lam_tolerance}.")
    R0_matrix = np.asarray(as_covariance(R0, 5, "R0"))
    bands = dict(CONVERGE_BAND)
    for q, v in (converge_band or {}).items():
        if q not in bands:
            raise ValueError(f"converge_band: unknown quantity {q!r}; use {list(bands)}.")
        bands[q] = float(v)
    window = (float(window[0]), float(window[1]))
    return min(int(keep), runs), window, R0_matrix, tuple(bands[q] for q in ESTIMATE_NAMES)


def describe_batch(
    e: np.ndarray,
    seed: np.ndarray,
    estimators: tuple[AbstractEstimator, ...],
    *,
    maneuver: AbstractManeuver | None,
    batched_maneuver: bool,
    vehicle: VehicleParams | None,
    tire: BurckhardtParams | None,
    vx0,
    dispersion: Dispersion | None,
    key,
) -> Batch:
    """The `Batch` of checked offsets and seeds: plant per run or common, dispersion drawn.

    Raises:
        ValueError: a batched manoeuvre without a batch axis, a bad vx0, a dispersion
            without a key or outside the physical range, an initial speed (true or the
            filters' vx0 - e) at or below `MIN_SPEED`.
    """
    runs = int(e.shape[0])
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
        plant = {
            "vehicle": _draw(_broadcast(vehicle, runs), dispersion.vehicle, "vehicle", key, 0,
                             runs),
            "tire": _draw(_broadcast(tire, runs), dispersion.tire, "tire", key, 1, runs),
            "maneuver": _draw(_broadcast(maneuver, runs, batched_maneuver), dispersion.maneuver,
                              "maneuver", key, 2, runs),
        }  # fmt: skip
        if dispersion.vx0:
            if not (np.isfinite(dispersion.vx0) and dispersion.vx0 >= 0):
                raise ValueError(f"Dispersion.vx0 must be a finite std >= 0, got {dispersion.vx0}.")
            noise = np.asarray(jax.random.normal(jax.random.fold_in(key, 3000), (runs,)), float)
            v0 = v0 * (1.0 + dispersion.vx0 * noise)
        plant = {k: _as_float_tree(v) for k, v in plant.items()} | {"vx0": v0}
    else:
        plant = {"vehicle": _as_float_tree(vehicle), "tire": _as_float_tree(tire),
                 "maneuver": _as_float_tree(maneuver), "vx0": np.asarray(v0[0])}  # fmt: skip
    check_speeds(v0, e, estimators)
    return Batch(e=e, seed=seed, vx0=np.asarray(v0, float), per_run_sim=per_run_sim, plant=plant)


def check_speeds(v0: np.ndarray, e: np.ndarray, estimators) -> None:
    """Raise ValueError unless every run starts above `MIN_SPEED` (vx0 (B,) [m/s]) and, for
    estimators with a design model, so does the filters' prior speed vx0 - e (e (B,))."""
    if np.any(v0 <= MIN_SPEED):
        j = int(np.argmax(v0 <= MIN_SPEED))
        raise ValueError(
            f"run {j} starts at vx0 = {v0[j]:.4g} m/s <= MIN_SPEED = {MIN_SPEED} m/s (the slips "
            "are undefined at low speed); raise vx0 or reduce Dispersion.vx0."
        )
    prior = v0 - e
    # Only estimators with a design model start from the offset prior vx0 - e.
    if any(est.model is not None for est in estimators) and np.any(prior <= MIN_SPEED):
        j = int(np.argmax(prior <= MIN_SPEED))
        raise ValueError(
            f"offset e = {e[j]:.4g} in run {j} puts the filters' initial speed vx0 - e = "
            f"{prior[j]:.4g} m/s at or below MIN_SPEED = {MIN_SPEED} m/s; use offsets "
            f"e < vx0 - {MIN_SPEED}."
        )


def resolve_devices(devices) -> list:
    """The devices to shard over: a count (the first K of `jax.devices()`), a list, or None
    for all.

    Raises:
        ValueError: a count < 1 or above the devices JAX sees, or an empty list.
    """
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
