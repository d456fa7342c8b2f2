"""The linear stochastic (LS) EKF as estimators: 17 states, forces as random walks.

`ls` is the thesis' filter (Q0 = 0.1 I); `ls_tuned` the same design model with honest force
covariances: the random-walk intensity of the four force states raised to
`LS_TUNED_FORCE_Q` (see `ls_tuned_estimator` for its provenance). In both, vx and vy are
unobservable (no LS measurement depends on them: their variance stays at the prior's for
the whole run), so their std is reported as NaN (`FilterEstimator.unobservable`).
"""

import jax.numpy as jnp

from .._types import Array, Float, ScalarLike
from ..filters.continuous import ContinuousOptions
from ..filters.ekf import FilterOptions
from ..filters.models.linear_stochastic import (
    FORCE_INDEX,
    THESIS_Q0,
    LinearStochasticModel,
)
from ..vehicle.plant import Trajectory
from ._base import EstimatorRun, FilterEstimator, estimator_factory


# A factory, not a module constant: building the model's arrays at import would start JAX's
# backend, after which the CPU device count can no longer be set (`vke montecarlo --devices`).
@estimator_factory
def ls_estimator() -> FilterEstimator:
    """The registered "ls" estimator: the thesis' LS EKF (Q0 = 0.1 I, P0 = 1e6 I)."""
    return FilterEstimator(
        name="ls",
        label="LS EKF",
        color="tab:orange",
        model=LinearStochasticModel(),
        options=FilterOptions(),
        thesis_filter="ls",
        description="17-state LS EKF, thesis Q0 = 0.1 I, P0 = 1e6 I",
        unobservable=LS_UNOBSERVABLE,
    )


# No LS measurement depends on vx, vy (only the dynamics couple them to the forces).
LS_UNOBSERVABLE = ("vx", "vy")
# Random-walk intensity of the force states Fxf, Fyf, Fxr, Fyr [N^2/s] in `ls_tuned`.
LS_TUNED_FORCE_Q = 1e6


def ls_tuned_model(force_q: float = LS_TUNED_FORCE_Q) -> LinearStochasticModel:
    """The LS design model with the force states' random-walk intensity `force_q` [N^2/s]
    (Q[i, i] of Fxf, Fyf, Fxr, Fyr; the other entries, R and the vehicle the thesis')."""
    q = jnp.full(17, THESIS_Q0).at[jnp.asarray(FORCE_INDEX)].set(force_q)
    return LinearStochasticModel(Q=jnp.diag(q))


@estimator_factory
def ls_tuned_estimator() -> FilterEstimator:
    """The registered "ls_tuned" estimator: the LS EKF with honest force covariances.

    Provenance: with the thesis' Q0 = 0.1 I the force std are far too small (thesis
    manoeuvre, 8 seeds x e = 0.1, 0.5, 1, window [0.5, 3] s: 3-sigma coverage 12-47%, mean
    z^2 1,240-4,700). A scan of the force states' random-walk intensity (1e4 ... 1e8 N^2/s)
    put the edge of >= 95% coverage with mean z^2 <= 3 on all four forces at about 3e5
    (Fxf, Fxr 95% / 2.0-2.8); 1e6 is taken for margin and for its lower RMSE (1e8
    diverges). Raising the chains' derivative states as well changed the results by < 1%, so
    they keep the thesis' 0.1; R is the thesis'. Measured with `vke reproduce --estimators
    ls,ls_tuned --seeds 8 --offsets 0.1,0.5,1`: coverage 97.6 / 99.9 / 97.9 / 100.0% and
    mean z^2 0.91 / 0.31 / 0.77 / 0.31 (Fxf / Fyf / Fxr / Fyr), force RMSE 92 / 185 / 84 /
    183 N against the thesis Q0's 489 / 9583 / 437 / 9517 N, r 99.8% / 0.91, none diverged.
    vx, vy are unobservable (NaN std) and keep their offsets as in `ls`.
    """
    return FilterEstimator(
        name="ls_tuned",
        label="LS EKF (tuned Q)",
        color="tab:olive",
        model=ls_tuned_model(),
        options=FilterOptions(),
        description=(
            "17-state LS EKF, force random-walk intensity 1e6 N^2/s (thesis Q0 = 0.1 "
            "elsewhere) chosen for 3-sigma coverage of the forces; vx, vy unobservable"
        ),
        unobservable=LS_UNOBSERVABLE,
    )


def run_ls(
    traj: Trajectory,
    z: Float[Array, "T 5"],
    e: ScalarLike,
    *,
    model: LinearStochasticModel | None = None,
    options: FilterOptions | None = None,
    continuous: ContinuousOptions | None = None,
) -> EstimatorRun:
    """The LS filter from the thesis prior with offset e (eq (66)) on sensor record z.

    Args:
        traj: the true trajectory (T samples; its inputs and initial state are used).
        z: (T, 5) sensor record [r, omega_f, omega_r, ax, ay].
        e: initial offset [m/s, m/s, rad/s] of vx, vy, r.
        model: the design model (default: the thesis LS model).
        options: continuous-discrete `run_filter` options.
        continuous: run the continuous-time (Kalman-Bucy) mode with these solver settings
            instead (`options` is then unused); `solve_stats` is filled.
    """
    ls = ls_estimator()
    est = ls.replace(model=ls.model if model is None else model,
                     options=ls.options if options is None else options)  # fmt: skip
    return est.run_record(traj, z, e, continuous=continuous)
