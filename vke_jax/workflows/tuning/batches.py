"""Tuning data (the thesis manoeuvre, or several, with training and held-out noise seeds) and
held-out figures of an estimator on it."""

from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._constants import ESTIMATE_NAMES, WINDOW
from ..._types import Array, Float
from ...estimators import AbstractEstimator, for_forward_runs, get_estimator, truth_of
from ...evaluation.metrics import rmse, window_mask
from ...exported_programs import persistent_program
from ...vehicle.maneuvers import AbstractManeuver, ThesisManeuver
from ...vehicle.params import BurckhardtParams, VehicleParams
from ...vehicle.plant import Trajectory, simulate
from ...vehicle.sensors import sample_sensors_per_seed
from .transforms import float_leaves_as_arrays


class TuningBatch(eqx.Module):
    """Data to tune on: one true trajectory and S noisy sensor records with offsets, or M
    of them stacked (`stack_batches`: M manoeuvres of one length, a leading axis on every
    leaf; a loss of `make_loss` is then the mean of its values on each).

    Attributes:
        traj: the true trajectory (its truth is used only by supervised losses).
        z: (S, T, 5) sensor records [r, omega_f, omega_r, ax, ay], or (M, S, T, 5).
        e: (S,) initial offsets of the filters [m/s, m/s, rad/s], or (M, S).
    """

    traj: Trajectory
    z: Float[Array, "*M S T 5"]
    e: Float[Array, "*M S"]

    @property
    def maneuvers(self) -> int | None:
        """M for stacked batches, None for a single one."""
        return int(self.z.shape[0]) if self.z.ndim == 4 else None

    def part(self, i: int) -> "TuningBatch":
        """The i-th manoeuvre's batch of stacked batches (the batch itself if single)."""
        if self.maneuvers is None:
            return self
        return jax.tree.map(lambda a: a[i], self)


def stack_batches(batches: Sequence[TuningBatch]) -> TuningBatch:
    """M single batches of equal shapes (one trajectory length, one seed count) as one.

    Raises:
        ValueError: no batch, a stacked one, or shapes that differ.
    """
    if not batches or any(b.maneuvers is not None for b in batches):
        raise ValueError("stack_batches needs one or more single (unstacked) batches.")
    shapes = {jax.tree.structure(b) for b in batches}
    leaves = [tuple(np.shape(a) for a in jax.tree.leaves(b)) for b in batches]
    if len(shapes) > 1 or len(set(leaves)) > 1:
        raise ValueError("the batches differ in shape: give every manoeuvre the same rate, "
                         "duration and number of seeds.")  # fmt: skip
    return jax.tree.map(lambda *a: jnp.stack(a), *batches)


def tuning_batches(
    n_train: int,
    n_test: int,
    e: float,
    rate: float,
    duration: float,
    *,
    tire=None,
    vehicle: VehicleParams | None = None,
    maneuver: AbstractManeuver | None = None,
) -> tuple[Trajectory, TuningBatch, TuningBatch]:
    """The true run of a manoeuvre (the thesis') and its training / held-out batches.

    Args:
        n_train, n_test: seeds of each batch (training seeds 0.., held-out 1000..).
        e: initial offset of the filters [m/s, m/s, rad/s].
        rate: sensor rate [Hz]. duration: run length [s].
        tire: the plant's tire law (default: the thesis' Burckhardt tire).
        vehicle: the plant's car (default: the thesis' `VehicleParams()`).
        maneuver: the manoeuvre (default `ThesisManeuver()`); the same seeds for every
            manoeuvre.

    Returns:
        (traj, train, test): the trajectory (T samples) and the two `TuningBatch`es,
        z of shape (n_train, T, 5) and (n_test, T, 5).
    """
    tire = BurckhardtParams() if tire is None else tire
    vehicle = VehicleParams() if vehicle is None else vehicle
    maneuver = ThesisManeuver() if maneuver is None else maneuver
    traj = simulate(vehicle, tire, maneuver, rate=rate, duration=duration)

    def batch(seeds):
        keys = jax.vmap(jax.random.key)(jnp.asarray(seeds))
        z = sample_sensors_per_seed(traj, keys)
        return TuningBatch(traj, z, jnp.full((len(seeds),), float(e)))

    return traj, batch(list(range(n_train))), batch(list(range(1000, 1000 + n_test)))


def held_out_runs(
    estimator: str | AbstractEstimator, model, batch: TuningBatch, window=WINDOW
) -> tuple[Float[Array, "S 7"], Float[Array, "S T"]]:
    """The estimator, with `model` as its design model and its own options, on every record
    of `batch`.

    One compiled program per estimator (its static settings) and batch shape, shared by
    every model (so the before/after comparisons of a tuning run compile once).

    Args:
        estimator: a registered name or an estimator with a design model.
        model: the design model to run. batch: the records.
        window: time window [s] of the RMSE.

    Returns:
        (rmse, lam): (S, 7) RMSE per seed of [vx, vy, r, Fxf, Fyf, Fxr, Fyr] over `window`
        [m/s, rad/s, N] and (S, T) the lambda estimates (NaN without lambda).
    """
    est = get_estimator(estimator).replace(model=float_leaves_as_arrays(model))
    return _held_out(for_forward_runs(est), tuple(window), batch.traj, batch.z, batch.e)


def _run_held_out(est, window, traj, z, e):
    mask = window_mask(traj.ts, window)

    def one(zz, ee):
        run = est.run_record(traj, zz, ee)
        return rmse(run.estimate, truth_of(traj), mask), run.lam

    return jax.vmap(one)(z, e)


# The estimator's arrays (its model) are traced, the rest (name, options, priors) and the
# window are static: the program is keyed on the estimator, not on its numbers, and kept
# traced on disk where the persistent cache is on (`persistent_program`).
_held_out = persistent_program(_run_held_out)


def held_out_rmse(
    estimator: str | AbstractEstimator, model, batch: TuningBatch, window=WINDOW
) -> dict[str, float]:
    """Mean over the batch's seeds of the RMSE per quantity over `window` [s].

    Args:
        estimator, model, batch, window: as `held_out_runs`.

    Returns:
        {"vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr"} in m/s, rad/s and N.
    """
    values = np.asarray(held_out_runs(estimator, model, batch, window)[0]).mean(axis=0)
    return {q: float(v) for q, v in zip(ESTIMATE_NAMES, values, strict=True)}


def format_rmse_table(
    rows: Mapping[str, Mapping[str, float]],
    names: Sequence[str] = ("vx", "vy", "Fxf", "Fyf", "Fxr", "Fyr"),
) -> str:
    """A text table of RMSE figures: one row per label, one column per quantity.

    Args:
        rows: {label: {quantity: RMSE}} (as from `held_out_rmse`), in m/s, rad/s or N.
        names: the quantities to show, in order.
    """
    lines = [f"{'held-out RMSE':24}" + "".join(f"{n:>10}" for n in names)]
    for label, values in rows.items():
        lines.append(f"{label:24}" + "".join(f"{values[n]:10.4g}" for n in names))
    return "\n".join(lines)
