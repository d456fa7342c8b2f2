"""The nonlinear deterministic (ND) EKF as an estimator, with the robust default settings.

`DEFAULT_ND_OPTIONS`, `DEFAULT_ND_Q_LAMBDA` and the model's wheel-speed noise are the
robust ND defaults (see `docs/model.md`, "Robust ND start"), all from the thesis' x0 and
P0 = 1e6 I; `THESIS_ND_OPTIONS` with `thesis_nd_model()` is the plain one-update-per-sample
EKF that the thesis' discrete equivalent would be (`estimators.nd_thesis`).
"""

import functools

from .._types import Array, Float, ScalarLike
from ..filters.continuous import ContinuousOptions
from ..filters.ekf import FilterOptions
from ..filters.models.nonlinear_deterministic import NonlinearDeterministicModel
from ..vehicle.plant import Trajectory
from ._base import EstimatorRun, FilterEstimator

# The split start: the first 20 samples (20 ms at 1 kHz) assimilate each measurement as 12
# re-linearised sub-updates whose information shares grow by 5x. And the physical bounds of
# the suspension states and lambda (`ND_BOUNDS`) as constraints, by PDF truncation after
# each sub-update: with P0 = 1e6 the Gaussian prior alone calls a heave of a kilometre
# plausible, and the suspension states are seen only through the product lambda * Fz, so
# without the bounds the first updates explain the accelerations by absurd heave/pitch and a
# wrong lambda (docs/model.md, "Robust ND start").
DEFAULT_ND_OPTIONS = FilterOptions(splits=12, split_samples=20, split_ratio=5.0, constrain=True)
THESIS_ND_OPTIONS = FilterOptions()
# Random-walk intensity of lambda [1/s] in the default ND filter (the thesis uses 0).
DEFAULT_ND_Q_LAMBDA = 0.01
# Prior variance of the suspension states (z_s, z_s_dot, theta, theta_dot) in the default ND
# filter: None is the thesis' 1e6, like every other state (the bounds above do the work).
DEFAULT_ND_SUSPENSION_P0 = None
# The continuous-time mode has no discrete update to apply the bounds after, so its ND
# filter carries them as a prior instead [m^2, m^2/s^2, rad^2, rad^2/s^2] (about the
# variance of a uniform over the bounds of the rates; wider than that of the positions).
CONTINUOUS_ND_SUSPENSION_P0 = 1.0


def default_nd_model(**kwargs) -> NonlinearDeterministicModel:
    """The default ND design model: thesis values plus `DEFAULT_ND_Q_LAMBDA` on lambda.

    Args:
        **kwargs: keywords of `NonlinearDeterministicModel` (q_lambda, Q, R, tire, ...).
    """
    kwargs.setdefault("q_lambda", DEFAULT_ND_Q_LAMBDA)
    return NonlinearDeterministicModel(**kwargs)


def thesis_nd_model(**kwargs) -> NonlinearDeterministicModel:
    """The ND design model exactly as the thesis has it: Q = 0, exact wheel-speed inputs."""
    kwargs.setdefault("wheel_speed_noise", None)
    return NonlinearDeterministicModel(**kwargs)


DESCRIPTION = (
    "8-state ND EKF, thesis x0 and P0 = 1e6 I with the robust start: split first updates, the "
    "suspension states' and lambda's physical bounds applied by PDF truncation, wheel-speed "
    "noise in the innovation covariance, lambda random walk; in continuous mode the bounds "
    "become a prior variance of 1 on the suspension states"
)


@functools.cache
def nd_estimator() -> FilterEstimator:
    """The registered "nd" estimator: the robust default ND EKF (built on first use, so that
    importing the package does not start JAX's backend)."""
    return FilterEstimator(
        name="nd", label="ND EKF", color="tab:blue", model=default_nd_model(),
        options=DEFAULT_ND_OPTIONS, suspension_P0=DEFAULT_ND_SUSPENSION_P0,
        continuous_suspension_P0=CONTINUOUS_ND_SUSPENSION_P0, thesis_filter="nd",
        description=DESCRIPTION,
    )  # fmt: skip


def run_nd(
    traj: Trajectory,
    z: Float[Array, "T 5"],
    e: ScalarLike,
    *,
    model: NonlinearDeterministicModel | None = None,
    options: FilterOptions | None = None,
    suspension_P0: ScalarLike | None = DEFAULT_ND_SUSPENSION_P0,
    continuous: ContinuousOptions | None = None,
) -> EstimatorRun:
    """The ND filter from the thesis prior with offset e (eq (69)) on sensor record z.

    Defaults are the robust ND settings (`default_nd_model`, `DEFAULT_ND_OPTIONS`,
    `DEFAULT_ND_SUSPENSION_P0` = the thesis' P0 = 1e6 I).

    Args:
        traj, z, e: as `run_ls`.
        model: the design model (default: `default_nd_model()`).
        options: continuous-discrete `run_filter` options (default `DEFAULT_ND_OPTIONS`).
        suspension_P0: prior variance of z_s, z_s_dot, theta, theta_dot (None: the
            thesis' 1e6), in either mode.
        continuous: run the continuous-time (Kalman-Bucy) mode with these solver settings
            instead (`options`, the split start and the bounds, is then unused: pass
            `suspension_P0=CONTINUOUS_ND_SUSPENSION_P0` for the physical prior).
    """
    nd = nd_estimator()
    est = nd.replace(
        model=nd.model if model is None else model,
        options=nd.options if options is None else options,
        suspension_P0=suspension_P0, continuous_suspension_P0=suspension_P0,
    )  # fmt: skip
    return est.run_record(traj, z, e, continuous=continuous)
