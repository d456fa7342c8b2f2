"""Losses of the parameters of an estimator's design model: rmse, nll and nees."""

from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._constants import ESTIMATE_NAMES, WINDOW
from ..._types import Array, Float
from ...estimators import AbstractEstimator, get_estimator, truth_of
from ...evaluation import consistency
from ...evaluation.metrics import window_mask
from ...filters.ekf import FilterOptions
from ...vehicle.sensors import check_smoothing_width, smooth_wheel_speeds
from .batches import TuningBatch

DEFAULT_SCALES = {"vx": 0.1, "vy": 0.1, "r": 0.01, "Fxf": 100.0, "Fyf": 100.0, "Fxr": 100.0,
                  "Fyr": 100.0}  # fmt: skip

# The NLL settings that recover the Burckhardt shape with the ND filter (measured on the
# thesis manoeuvre, 250 Hz, 4 seeds, true c1: the Gaussian NLL on raw wheel speeds is lowest
# near c2 = 38, this one near c2 = 26-28). The averaging width is in seconds: 36 ms is
# 9 samples at 250 Hz, 37 at 1 kHz.
ROBUST_ND_NLL = {"dof": 5.0, "wheel_speed_smoothing_s": 0.036}


def tunable_estimator(estimator: str | AbstractEstimator) -> AbstractEstimator:
    """The estimator (a registered name or an object) checked to have a design model.

    Raises:
        ValueError: an unknown name, or an estimator without a design model to tune.
    """
    est = get_estimator(estimator)
    if est.model is None:
        raise ValueError(f"the {est.name} estimator has no design model to tune.")
    return est


def wheel_speed_smoothing_problem(estimator: AbstractEstimator) -> str | None:
    """Why the estimator cannot run on averaged wheel speeds, or None if it can.

    Averaging is for a design model whose wheel speeds are inputs (`input_names` has
    omega_f) and that carries their noise (a `wheel_speed_noise`), which the average
    divides.
    """
    model = estimator.model
    if model is None or "omega_f" not in model.input_names:
        return (f"is for a filter whose wheel speeds are inputs (nd_inputs, nd_static); "
                f"the {estimator.name.upper()} filter measures them.")  # fmt: skip
    if not hasattr(model, "wheel_speed_noise"):
        return (f"needs a model with a wheel_speed_noise; the {estimator.name} model has "
                "none.")  # fmt: skip
    return None


def smoothing_width(seconds: float, rate: float) -> int:
    """The odd number of samples closest to `seconds` [s] at `rate` [Hz] (1 for seconds <= 0).

    Raises:
        ValueError: a non-finite time, or a rate that is not finite and > 0.
    """
    if not (np.isfinite(seconds) and np.isfinite(rate) and rate > 0):
        raise ValueError(f"need a finite time and a positive rate, got {seconds!r}, {rate!r}.")
    return 2 * int(round(max(seconds, 0.0) * rate / 2.0)) + 1


def student_t_nll(result, dof: float) -> Float[Array, " T"]:
    """Per-sample negative log-likelihood of the innovations under a Student-t.

    The innovation y_k (m_k measured entries) is taken as multivariate t with `dof` degrees
    of freedom and scale matrix S_k (the filter's innovation covariance): the Gaussian's
    log det S_k stays, its quadratic NIS/2 becomes (nu + m)/2 log(1 + NIS/nu), which grows
    only logarithmically for outliers. Tends to the Gaussian NLL as nu -> inf.

    Args:
        result: a `FilterResult` (uses loglik, nis, num_measured: (T,) each).
        dof: degrees of freedom nu > 0.

    Returns:
        (T,) NLL per sample [nats]; 0 where nothing was measured.
    """
    m = result.num_measured.astype(result.nis.dtype)
    logdet = -2.0 * result.loglik - result.nis - m * jnp.log(2.0 * jnp.pi)
    norm = (jax.scipy.special.gammaln((dof + m) / 2) - jax.scipy.special.gammaln(dof / 2)
            - 0.5 * m * jnp.log(dof * jnp.pi))  # fmt: skip
    return 0.5 * logdet + 0.5 * (dof + m) * jnp.log1p(result.nis / dof) - norm


LOSS_KINDS = ("rmse", "nll", "nees", "anees", "consistency")
# The losses that take the NEES of the states with a truth (their covariance, not the std).
_NEES_KINDS = ("anees", "consistency")
# The tolerances of the "consistency" loss's two terms, in log units: the ANEES target is a
# factor 2 either side of the state count; the ANIS target is its 95% band over 1,000 runs
# of 5 signals (1.96 sqrt(2 / (5 * 1000)) = 3.9% either side of 5) on >= 90% of the
# samples, and a sample's ANIS spreads 2% about its mean, so the mean may miss 5 by 1.3%
# at most: (3.9% - 1.29 * 2%). With the band's 3.9% instead the tuner traded the step
# steer's ANIS (87.8% of its samples inside) for the thesis manoeuvre's ANEES.
ANEES_LOG_TOLERANCE = float(np.log(2.0))
ANIS_LOG_TOLERANCE = 0.013


def _check_loss_arguments(kind, est, quantities, dof, wheel_speed_smoothing) -> None:
    if kind not in LOSS_KINDS:
        raise ValueError(f"loss must be one of {', '.join(LOSS_KINDS)}, got {kind!r}.")
    if kind in _NEES_KINDS and not (est.nees_states and est.nis_dof):
        raise ValueError(f"the {kind} loss needs states with a truth and measurements; "
                         f"{est.name} lacks them.")  # fmt: skip
    if dof is not None and (kind != "nll" or not np.isfinite(dof) or dof <= 0):
        raise ValueError(f"dof is for the 'nll' loss and must be finite and > 0, got {dof!r}.")
    if wheel_speed_smoothing != 1:
        problem = wheel_speed_smoothing_problem(est)
        if problem is not None:
            raise ValueError(f"wheel_speed_smoothing {problem}")
        check_smoothing_width(wheel_speed_smoothing)
    unknown = [q for q in quantities if q not in ESTIMATE_NAMES]
    if unknown:
        raise ValueError(f"unknown quantities {unknown}; choose from {list(ESTIMATE_NAMES)}.")


def make_loss(
    kind: str,
    estimator: str | AbstractEstimator,
    *,
    quantities: Sequence[str] = ESTIMATE_NAMES,
    scales: Mapping[str, float] | None = None,
    window: tuple[float, float] = WINDOW,
    options: FilterOptions | None = None,
    dof: float | None = None,
    wheel_speed_smoothing: int = 1,
) -> "Loss":
    """A loss `loss(model, batch) -> scalar` that runs the estimator over every seed.

    The parameters are the estimator's design model: the loss runs
    `estimator.replace(model=model).run_record(traj, z, e)` on each record of the batch
    (a `TuningBatch`, S seeds), from the thesis prior with the batch's offsets. On stacked
    batches (`stack_batches`, M manoeuvres) it is the mean of the M manoeuvres' losses.

    Args:
        kind: one of `LOSS_KINDS` (see the package docstring).
        estimator: a registered name ("ls", "nd", ...) or an estimator with a design model.
        quantities: which of [vx, vy, r, Fxf, Fyf, Fxr, Fyr] the rmse/nees losses use.
        scales: RMSE scale per quantity (defaults `DEFAULT_SCALES`), in its SI unit.
        window: time window [s] of the losses.
        options: filter options (default: the estimator's own, e.g. the ND robust start).
        dof: "nll" only: None for the Gaussian likelihood of the innovations, or the
            degrees of freedom nu > 0 of a Student-t likelihood with scale matrix S (robust:
            a few samples the model cannot explain, e.g. just after a friction jump, pull
            the optimum much less).
        wheel_speed_smoothing: for a model with wheel-speed inputs and a
            `wheel_speed_noise` (ND): an odd width > 1 runs the filter on wheel speeds
            averaged over that many samples (`sensors.smooth_wheel_speeds`) with the
            model's wheel-speed noise divided by the width. Against the input-noise bias of
            the likelihood when tuning the tire curve; the tuned parameters are for raw
            data (the division happens inside the loss only).

    Returns:
        A `Loss`, loss(model, batch) -> () scalar: "rmse" dimensionless, "nll" nats per sample,
        "nees", "anees" and "consistency" dimensionless.

    Raises:
        ValueError: an unknown loss, estimator or quantity, an estimator without a design
            model, or an option that does not apply.
    """
    est = tunable_estimator(estimator)
    _check_loss_arguments(kind, est, quantities, dof, wheel_speed_smoothing)
    if options is not None:
        est = est.replace(options=options)
    scales = {**DEFAULT_SCALES, **(scales or {})}
    if kind == "nees":  # an unobservable quantity has a NaN std (no NEES): left out
        quantities = [q for q in quantities if q not in getattr(est, "unobservable", ())]
        if not quantities:
            raise ValueError(f"the nees loss has no quantity left: {est.name} reports no "
                             "std of the ones asked for; choose others.")  # fmt: skip
    return Loss(kind, est, tuple(quantities), tuple(float(scales[q]) for q in quantities),
                tuple(float(w) for w in window), None if dof is None else float(dof),
                int(wheel_speed_smoothing))  # fmt: skip


class Loss(eqx.Module):
    """A loss of an estimator's design model, `loss(model, batch) -> scalar` (`make_loss`).

    A Module rather than a closure: its settings are fields the programs that run it can
    key on, so a `fit` of the same loss in a later process loads its traced gradient
    program (`exported_programs`) instead of tracing it again.

    Attributes:
        kind: one of `LOSS_KINDS`. estimator: the estimator whose design model is tuned (its
            own model is replaced by the one the loss is called with).
        quantities: the quantities of the rmse/nees losses. scales: their RMSE scales [SI].
        window: the losses' time window [s]. dof: the Student-t degrees of freedom of the
            nll loss (None: Gaussian). wheel_speed_smoothing: the wheel speeds' averaging
            width [samples] (1: none).
    """

    kind: str = eqx.field(static=True)
    estimator: AbstractEstimator
    quantities: tuple[str, ...] = eqx.field(static=True)
    scales: tuple[float, ...] = eqx.field(static=True)
    window: tuple[float, float] = eqx.field(static=True)
    dof: float | None = eqx.field(static=True)
    wheel_speed_smoothing: int = eqx.field(static=True)

    # Hashed and compared as the function it is (its fields hold arrays, which a Module
    # would hash): `jax.jit(loss)` caches it as it did the closure this class replaced.
    def __hash__(self):
        return object.__hash__(self)

    def __eq__(self, other):
        return self is other

    def _one(self, model, traj, z, e):
        kind, est, width = self.kind, self.estimator, self.wheel_speed_smoothing
        if width != 1:
            z = smooth_wheel_speeds(z, width)
            if model.wheel_speed_noise is not None:
                model = eqx.tree_at(
                    lambda m: m.wheel_speed_noise, model, model.wheel_speed_noise / width
                )
        # The anees losses' NEES comes from inside the run: no (T, n, n) covariances kept.
        run = est.replace(model=model).run_record(traj, z, e, nees=kind in _NEES_KINDS)
        mask = window_mask(traj.ts, self.window).astype(float)
        if kind == "nll":
            # Over the window: the first samples are dominated by the P0 = 1e6 prior.
            nll = -run.result.loglik if self.dof is None else student_t_nll(run.result, self.dof)
            return jnp.sum(mask * nll) / jnp.sum(mask)
        if kind in _NEES_KINDS:
            nees, nis = consistency.nees_nis_series(est, run, traj)
            return jnp.stack([jnp.sum(mask * nees), jnp.sum(mask * nis)]) / jnp.sum(mask)
        idx = jnp.array([ESTIMATE_NAMES.index(q) for q in self.quantities])
        err = (run.estimate - truth_of(traj))[:, idx]
        if kind == "rmse":
            return jnp.sum(mask[:, None] * err**2, axis=0) / jnp.sum(mask)
        nees = jnp.sum((err / run.std[:, idx]) ** 2, axis=-1)
        return jnp.sum(mask * nees) / jnp.sum(mask)

    def _single(self, model, traj, z, e):
        kind, est = self.kind, self.estimator
        per_seed = jax.vmap(self._one, in_axes=(None, None, 0, 0))(model, traj, z, e)
        if kind == "nll":
            return jnp.mean(per_seed)
        if kind == "rmse":
            mse = jnp.mean(per_seed, axis=0)  # (k,) mean square error over seeds
            return jnp.mean(mse / jnp.array(self.scales) ** 2)
        if kind in _NEES_KINDS:
            # The log of ANEES / n: a filter twice too confident costs what one twice too
            # cautious does, so manoeuvres on either side of consistency pull alike.
            anees, anis = jnp.mean(per_seed, axis=0)
            state = jnp.log(anees / len(est.nees_states))
            if kind == "anees":
                return state**2
            innovation = jnp.log(anis / est.nis_dof)
            return (state / ANEES_LOG_TOLERANCE) ** 2 + (innovation / ANIS_LOG_TOLERANCE) ** 2
        return (jnp.mean(per_seed) / len(self.quantities) - 1.0) ** 2

    def __call__(self, model, batch: TuningBatch) -> Float[Array, ""]:
        """The loss of design model `model` on `batch` (a `TuningBatch`): a () scalar."""
        if batch.maneuvers is None:
            return self._single(model, batch.traj, batch.z, batch.e)
        # One program for every manoeuvre: the trajectories are stacked, not unrolled.
        per_maneuver = jax.vmap(self._single, in_axes=(None, 0, 0, 0))(
            model, batch.traj, batch.z, batch.e
        )
        return jnp.mean(per_maneuver)
