"""The nonlinear deterministic (ND) EKF as an estimator, with the robust default settings.

The registered "nd" is the consistent ND filter: the wheel speeds are states measured with
their noise and driven by the tire forces and unknown wheel torques (`NDWheelStateModel`,
errors in variables), with the process noise
`DEFAULT_ND_Q` and lambda's gain factor `DEFAULT_ND_LAMBDA_GATE` (docs/model.md, "Honest
uncertainty"), and the robust start
`DEFAULT_ND_OPTIONS` (docs/model.md, "Robust ND start"), from the thesis' x0 and
P0 = 1e6 I with the suspension states' physical prior `DEFAULT_ND_SUSPENSION_P0`.
"nd_inputs" is the previous default: the thesis' 8-state model with the measured wheel
speeds as inputs (`input_nd_model`: their noise in the innovation covariance, a lambda
random walk `DEFAULT_ND_Q_LAMBDA`), accurate but with a covariance many times too small.
`THESIS_ND_OPTIONS` with `thesis_nd_model()` is the plain one-update-per-sample EKF that the
thesis' discrete equivalent would be (`estimators.nd_thesis`).
"""

from .._types import Array, Float, ScalarLike
from ..filters.continuous import ContinuousOptions
from ..filters.ekf import FilterOptions
from ..filters.models.nd_wheel_states import WHEEL_STATE_NAMES, NDWheelStateModel
from ..filters.models.nonlinear_deterministic import NonlinearDeterministicModel
from ..vehicle.plant import Trajectory
from ._base import EstimatorRun, FilterEstimator, estimator_factory

# The split start: the first 20 samples (20 ms at 1 kHz) assimilate each measurement as 12
# re-linearised sub-updates whose information shares grow by 5x. And the physical bounds of
# the suspension states and lambda (`ND_BOUNDS`) as constraints, by PDF truncation after
# each sub-update: with P0 = 1e6 the Gaussian prior alone calls a heave of a kilometre
# plausible, and the suspension states are seen only through the product lambda * Fz, so
# without the bounds the first updates explain the accelerations by absurd heave/pitch and a
# wrong lambda (docs/model.md, "Robust ND start").
DEFAULT_ND_OPTIONS = FilterOptions(splits=12, split_samples=20, split_ratio=5.0, constrain=True)
THESIS_ND_OPTIONS = FilterOptions()
# Random-walk intensity of lambda [1/s] in the ND filters with wheel-speed inputs
# ("nd_inputs", "nd_static"; the thesis uses 0).
DEFAULT_ND_Q_LAMBDA = 0.01
# Process-noise spectral density of the default ND filter ("nd", `NDWheelStateModel`), per
# state [SI units squared per second]: a little white noise on vx, vy and r (the body
# equations' model error), a trace on the suspension states (their variance would otherwise
# decay to a denormal: the damped suspension forgets its start), a trace on the wheel speeds
# (they follow the tire forces and the wheel torques), lambda's random walk, and the wheel
# torques' random walk (the brake and drive torques the ND filter does not know; a brake
# applied or released is the torque jump test's). The output, rounded to two digits, of
# `vke tune --filter nd --tune q --loss consistency --maneuvers
# thesis,step-steer,sine-dwell,friction-step --train-seeds 4 --test-seeds 2 --steps 15`
# started (`--init q_vx=...`) from a grid point and with the torques' walk held at the
# grid's 2e4 (`--hold q_tau_f,q_tau_r`): tuned too, it rose to 3-4.5e4 and left the step
# steer's ANIS inside its bounds on 89.9% of 1,000 runs' samples, under the 90% target
# (docs/model.md, "Honest uncertainty", gives the whole command and the measurements).
DEFAULT_ND_Q = {"vx": 7.8e-8, "vy": 2.3e-6, "r": 3.2e-8, "z_s": 7.3e-11, "z_s_dot": 7.0e-10,
                "theta": 8.6e-11, "theta_dot": 7.9e-10, "omega_f": 4.8e-9, "omega_r": 5.3e-9,
                "lam": 1.1e-6, "tau_f": 2e4, "tau_r": 2e4}  # fmt: skip
# k of lambda's gain factor in the default ND filter (`NDWheelStateModel.gain_scale`):
# lambda takes half its optimal gain where its sensitivity is 3 of its standard deviations.
# Without it the coasting after the thesis manoeuvre's release pulls lambda down by the
# errors-in-variables attenuation, and the smoother narrows the std around that bias.
# Chosen by a grid over k on the four manoeuvres (docs/model.md, "Honest uncertainty").
DEFAULT_ND_LAMBDA_GATE = 3.0
# c of the jump test on lambda in the default ND filter (`NDWheelStateModel.adaptive_noise`):
# a sample whose innovation along lambda's sensitivity is more than c in chi-square(1) units
# (p = 6e-7 while the friction holds still) widens the prediction by the jump it shows. A
# friction change is then followed within a sample or a few, and lambda's random walk can be
# small: with a walk strong enough to follow the friction drop (0.2), the accelerometers'
# innovations were ~2x too small wherever the friction is constant (docs/model.md, "Honest
# uncertainty"). 25 and 50 gave the same numbers on the four manoeuvres; 16 fired falsely
# and tripled the thesis manoeuvre's lambda error.
DEFAULT_ND_JUMP_THRESHOLD = 25.0
# c of the same test on each wheel speed, for a step of its wheel torque
# (`NDWheelStateModel.torque_jump`): the thesis manoeuvre's brake release crosses it within a
# few samples, and the torques' walk can stay small where they hold still. 9 and 12 fired
# while no torque stepped.
DEFAULT_ND_TORQUE_JUMP_THRESHOLD = 16.0
# Lambda's random walk while the tires coast [1/s] and the sensitivity below which they count
# as coasting [m/s^2 per unit lambda] (`NDWheelStateModel.q_lambda_coasting`): nothing measures
# the friction then, so its std must widen until the tires work again. 0.2 is the walk the
# previous default had everywhere; 0.1 m/s^2 against 0.3 cut the thesis manoeuvre's lambda
# error after its coasting by half at the same width (0.18 against 0.19 after 0.5 s).
DEFAULT_ND_Q_LAMBDA_COASTING = 0.2
DEFAULT_ND_COASTING_SENSITIVITY = 0.1
# Prior variance of the suspension states (z_s, z_s_dot, theta, theta_dot) of the default ND
# filter [m^2, m^2/s^2, rad^2, rad^2/s^2]: a car driving normally (std 3 cm of heave, 1.8 deg
# of pitch, 3 cm/s and 1.8 deg/s of their rates). With the thesis' 1e6 (only the bounds
# above to hold them) about 8% of the runs of a manoeuvre that brakes and steers from t = 0
# start with a pitch oscillation of ~2 rad/s that the filter explains by a wrong vy and
# lambda, confident at 100x its errors (docs/model.md, "Honest uncertainty").
DEFAULT_ND_SUSPENSION_P0 = 1e-3
# The previous default's ("nd_inputs"): the thesis' 1e6, like every other state.
INPUT_ND_SUSPENSION_P0 = None
# The continuous-time mode has no discrete update to apply the bounds after, so its ND
# filter carries them as a prior instead [m^2, m^2/s^2, rad^2, rad^2/s^2] (about the
# variance of a uniform over the bounds of the rates; wider than that of the positions).
CONTINUOUS_ND_SUSPENSION_P0 = 1.0


def default_nd_model(**kwargs) -> NDWheelStateModel:
    """The default ND design model: wheel speeds and torques as states, process noise
    `DEFAULT_ND_Q`, lambda's gain factor `DEFAULT_ND_LAMBDA_GATE`, the jump test on lambda at
    `DEFAULT_ND_JUMP_THRESHOLD`, lambda's walk while the tires coast
    `DEFAULT_ND_Q_LAMBDA_COASTING`.

    Args:
        **kwargs: keywords of `NDWheelStateModel` (Q, q_lambda, q_torque, R, tire, ...).

    Example:
        >>> model = default_nd_model(q_lambda=0.1)
        >>> float(model.Q[9, 9]), float(model.Q[10, 10])
        (0.1, 20000.0)
    """
    kwargs.setdefault("Q", tuple(DEFAULT_ND_Q[n] for n in WHEEL_STATE_NAMES))
    kwargs.setdefault("lambda_gate", DEFAULT_ND_LAMBDA_GATE)
    kwargs.setdefault("lambda_jump", DEFAULT_ND_JUMP_THRESHOLD)
    kwargs.setdefault("torque_jump", DEFAULT_ND_TORQUE_JUMP_THRESHOLD)
    kwargs.setdefault("q_lambda_coasting", DEFAULT_ND_Q_LAMBDA_COASTING)
    kwargs.setdefault("coasting_sensitivity", DEFAULT_ND_COASTING_SENSITIVITY)
    return NDWheelStateModel(**kwargs)


def input_nd_model(**kwargs) -> NonlinearDeterministicModel:
    """The ND design model with measured wheel-speed inputs ("nd_inputs"): thesis values
    plus `DEFAULT_ND_Q_LAMBDA` on lambda and the wheel-speed noise in S.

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
    "12-state ND EKF with the wheel speeds as states measured with their noise, spun by the "
    "tire forces and the unknown wheel torques (random walks), a process noise tuned for "
    "consistency, lambda's gain scaled down while the tires coast, jump tests that widen "
    "lambda's prediction at a friction change and a wheel torque's at a brake applied or "
    "released, lambda's walk while the tires coast; thesis x0 and "
    "P0 = 1e6 I (the suspension states: 1e-3, a "
    "car driving normally) with the robust start: split first updates, the suspension "
    "states' and lambda's physical bounds applied by PDF truncation; "
    "in continuous mode the bounds become a prior variance of 1 on the suspension states"
)
INPUTS_DESCRIPTION = (
    "8-state ND EKF with the measured wheel speeds as inputs (their noise in the innovation "
    "covariance and the outputs' std), lambda random walk, the robust start of nd; accurate, "
    "but its covariance is many times too small (the previous default)"
)


@estimator_factory
def nd_estimator() -> FilterEstimator:
    """The registered "nd" estimator: the robust default ND EKF (built on first use, so that
    importing the package does not start JAX's backend)."""
    return FilterEstimator(
        name="nd", label="ND EKF", color="tab:blue", model=default_nd_model(),
        options=DEFAULT_ND_OPTIONS, suspension_P0=DEFAULT_ND_SUSPENSION_P0,
        continuous_suspension_P0=CONTINUOUS_ND_SUSPENSION_P0, thesis_filter="nd",
        description=DESCRIPTION,
    )  # fmt: skip


@estimator_factory
def nd_inputs_estimator() -> FilterEstimator:
    """The registered "nd_inputs" estimator: the ND EKF with wheel-speed inputs (the default
    before the wheel speeds became states)."""
    return nd_estimator().replace(
        name="nd_inputs", label="ND EKF (wheel-speed inputs)", color="tab:purple",
        model=input_nd_model(), description=INPUTS_DESCRIPTION,
        suspension_P0=INPUT_ND_SUSPENSION_P0,
    )  # fmt: skip


def run_nd(
    traj: Trajectory,
    z: Float[Array, "T 5"],
    e: ScalarLike,
    *,
    model: NDWheelStateModel | NonlinearDeterministicModel | None = None,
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
