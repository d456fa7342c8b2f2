"""The estimators of the thesis on one simulated record, with their default settings.

`DEFAULT_ND_OPTIONS`, `DEFAULT_ND_Q_LAMBDA` and the model's wheel-speed noise are the
robust ND defaults (see `docs/model.md`, "Robust ND start"), all from the thesis' x0 and
P0 = 1e6 I; `THESIS_ND_OPTIONS` with `thesis_nd_model()` is the plain one-update-per-sample
EKF that the thesis' discrete equivalent would be.
"""

import equinox as eqx
import jax.numpy as jnp

from .._types import Array, Float, ScalarLike
from ..filters.continuous import ContinuousOptions, ContinuousStats, run_continuous_filter
from ..filters.ekf import FilterOptions, FilterResult, run_filter
from ..filters.models.kinematic import kinematic_estimate
from ..filters.models.linear_stochastic import LinearStochasticModel, ls_initial_state
from ..filters.models.nonlinear_deterministic import NonlinearDeterministicModel, nd_initial_state
from ..vehicle.plant import Trajectory

ESTIMATE_NAMES = ("vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr")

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
    """The default ND design model: thesis values plus `DEFAULT_ND_Q_LAMBDA` on lambda."""
    kwargs.setdefault("q_lambda", DEFAULT_ND_Q_LAMBDA)
    return NonlinearDeterministicModel(**kwargs)


def thesis_nd_model(**kwargs) -> NonlinearDeterministicModel:
    """The ND design model exactly as the thesis has it: Q = 0, exact wheel-speed inputs."""
    kwargs.setdefault("wheel_speed_noise", None)
    return NonlinearDeterministicModel(**kwargs)


class EstimatorRun(eqx.Module):
    """What one estimator produced on one record.

    Attributes:
        estimate: (T, 7) [vx, vy, r, Fxf, Fyf, Fxr, Fyr] (NaN where the estimator has none).
        std: (T, 7) standard deviations from the covariance (NaN where none).
        diverged: () whether the filter diverged.
        lam: (T,) lambda estimate (NaN where none).
        result: the full filter output, or None (kinematic).
        solve_stats: the solver's statistics in continuous mode, else None.
    """

    estimate: Float[Array, "T 7"]
    std: Float[Array, "T 7"]
    diverged: Array
    lam: Float[Array, " T"]
    result: FilterResult | None
    solve_stats: ContinuousStats | None = None


def _integrate(model, x0, P0, traj, u, y, options, continuous):
    """`run_filter` (continuous-discrete), or the continuous-time mode when asked."""
    if continuous is None:
        return run_filter(model, x0, P0, traj.ts, u, y, options=options), None
    return run_continuous_filter(model, x0, P0, traj.ts, u, y, **continuous.as_kwargs())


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
    model = LinearStochasticModel() if model is None else model
    u, y = model.signals(traj.inputs[:, 0], traj.inputs[:, 1], z)
    x0, P0 = ls_initial_state(
        e, vx0=traj.states[0, 0], omega_f0=traj.states[0, 3], omega_r0=traj.states[0, 4],
        Rw=model.vehicle.Rw,
    )  # fmt: skip
    result, stats = _integrate(model, x0, P0, traj, u, y, options, continuous)
    return EstimatorRun(
        result.outputs, result.outputs_std, result.diverged,
        jnp.full(traj.ts.shape, jnp.nan), result, stats,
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
            thesis' 1e6).
        continuous: run the continuous-time (Kalman-Bucy) mode with these solver settings
            instead (`options`, the split start and the bounds, is then unused: pass
            `suspension_P0=CONTINUOUS_ND_SUSPENSION_P0` for the physical prior).
    """
    model = default_nd_model() if model is None else model
    options = DEFAULT_ND_OPTIONS if options is None else options
    u, y = model.signals(traj.inputs[:, 0], None, z)
    x0, P0 = nd_initial_state(e, vx0=traj.states[0, 0], suspension_P0=suspension_P0)
    result, stats = _integrate(model, x0, P0, traj, u, y, options, continuous)
    return EstimatorRun(
        result.outputs[:, :7], result.outputs_std[:, :7], result.diverged,
        result.outputs[:, 7], result, stats,
    )  # fmt: skip


def run_kinematic(traj: Trajectory, z: Float[Array, "T 5"]) -> EstimatorRun:
    """The zero-slip kinematic estimator (eq (43)) on sensor record z."""
    vxy = kinematic_estimate(traj.inputs[:, 0], z[:, 1], z[:, 2], z[:, 0])
    nan = jnp.full((traj.ts.shape[0], 5), jnp.nan)
    estimate = jnp.concatenate([vxy, nan], axis=-1)
    return EstimatorRun(
        estimate, jnp.full_like(estimate, jnp.nan), jnp.array(False),
        jnp.full(traj.ts.shape, jnp.nan), None,
    )  # fmt: skip


def truth_of(traj: Trajectory) -> Float[Array, "T 7"]:
    """The true [vx, vy, r, Fxf, Fyf, Fxr, Fyr] of a trajectory."""
    return jnp.concatenate([traj.states[:, :3], traj.forces], axis=-1)
