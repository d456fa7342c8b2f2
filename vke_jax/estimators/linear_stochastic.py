"""The thesis' linear stochastic (LS) EKF as an estimator: 17 states, forces as random walks."""

import functools

from .._types import Array, Float, ScalarLike
from ..filters.continuous import ContinuousOptions
from ..filters.ekf import FilterOptions
from ..filters.models.linear_stochastic import LinearStochasticModel
from ..vehicle.plant import Trajectory
from ._base import EstimatorRun, FilterEstimator


# A factory, not a module constant: building the model's arrays at import would start JAX's
# backend, after which the CPU device count can no longer be set (`vke montecarlo --devices`).
@functools.cache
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
