"""The ND design model with the wheel speeds as states (errors in variables, 12 states).

The thesis' ND model (`nonlinear_deterministic`) takes the measured wheel speeds as exact
inputs. Its tire forces are then functions of the wheel-speed noise, and the same noisy
sample enters the update at sample k (through D Sigma_u D^T in S) and the prediction from
k to k+1 (held): the prediction and measurement noises are correlated and the update
ignores it, so the reported covariance is many times too small (docs/model.md, "Honest
uncertainty"). Here the true wheel speeds are states, measured with their sensor noise:
every noise source is in P, the forces' std is exact to first order, and the accelerometers
refine the wheel speeds (the force they measure pins the slip).

State x = [vx, vy, r, z_s, z_s_dot, theta, theta_dot, omega_f, omega_r, lam, tau_f, tau_r]
in [m/s, m/s, rad/s, m, m/s, rad, rad/s, rad/s, rad/s, -, N m, N m]; input u = [delta] (no
brake torque); measurements [omega_f, omega_r, r, ax, ay] (the order of a log's columns).
The first eight states follow the ND model's physics (`nd_dynamics`). The wheels spin by
the plant's own law, Iw omega_dot = -Rw Fx + tau (eqs (4)-(5)), with the net torque tau on
each wheel (drive minus brake; the thesis' -Kb Tb, -(1 - Kb) Tb) unknown to the ND filter
and estimated as a random walk: a brake applied or released is a change of tau, and between
such changes the wheel speeds follow the tire forces exactly (a locked wheel spinning up
after the release included), which a random walk on omega itself could not.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._checks import as_covariance, as_noise_density, check_positive
from ..._linalg import cho_solve_unrolled
from ..._types import Array, Float, ScalarLike
from ...vehicle.body import planar_accelerations
from ...vehicle.params import DEFAULT_R0, BurckhardtParams, VehicleParams
from ...vehicle.tire import TireParams
from ..ekf import AbstractDesignModel
from .nonlinear_deterministic import (
    ND_OUTPUT_NAMES,
    nd_body_derivatives,
    nd_is_plausible,
    nd_state_bounds,
    nd_terms,
)

WHEEL_STATE_NAMES = (
    "vx", "vy", "r", "z_s", "z_s_dot", "theta", "theta_dot", "omega_f", "omega_r", "lam",
    "tau_f", "tau_r",
)  # fmt: skip
WHEEL_MEASUREMENT_NAMES = ("omega_f", "omega_r", "r", "ax", "ay")
# Rows of the 5-sensor vector [r, omega_f, omega_r, ax, ay] in the measurement order above.
_SENSOR_ROWS = (1, 2, 0, 3, 4)
_BODY = slice(0, 7)
_WHEELS = slice(7, 9)
_LAMBDA = 9
_TORQUES = slice(10, 12)
# The states whose uncertainty spreads lambda's sensitivity: all but lambda and the torques.
_SENSITIVE = np.arange(9)
# |tau| beyond this [N m] is no car's wheel torque: a diverged filter.
_MAX_TORQUE = 1e5
# The longest prediction sub-step [s]: in the linear slip range the wheel spin is stiff,
# rate Rw^2 C_kappa / (Iw vx) ~ 6200 / vx per second on a dry road, and one RK4 step is
# stable below h * rate = 2.8: 1 ms keeps it so above ~2.2 m/s. At 100 Hz with one step per
# sample the vx RMSE at 8 m/s was 8x that with four (docs/model.md, "Honest uncertainty").
ND_WHEEL_MAX_STEP = 1e-3


class NDWheelStateModel(AbstractDesignModel):
    """The ND model with the wheel speeds as states measured with their noise and the wheel
    torques as random walks (12 states).

    Attributes:
        vehicle, tire: the parameters the filter believes (default: the true ones).
        Q: (12, 12) process-noise spectral density, in the state order above.
        R: (5, 5) per-sample covariance of [omega_f, omega_r, r, ax, ay] (default the
            thesis' sensor noise, `DEFAULT_R0`).

    Args:
        Q: (12, 12), (12,) diagonal or a scalar; default 0 except the shortcuts below.
        q_velocity: white-noise intensity on vx and vy [(m/s)^2/s] (model error of the body
            equations: the tire curve, the load transfer).
        q_yaw_rate: on r [(rad/s)^2/s].
        q_wheel: on omega_f and omega_r [(rad/s)^2/s] (wheel-dynamics model error).
        q_lambda: random-walk intensity of lambda [1/s].
        q_torque: random-walk intensity of tau_f and tau_r [(N m)^2/s] (how fast the
            driver's brake and drive torques change).
        lambda_gate: k [-] of lambda's gain factor (`gain_scale`): lambda takes half its
            optimal gain where its sensitivity is k of its own standard deviations; 0
            gives the plain EKF gain.
        lambda_jump: c [-] of lambda's jump test (`adaptive_noise`): a sample whose
            innovation along lambda's sensitivity is t > c (chi-square(1) while lambda
            holds still) adds to lambda's predicted variance what brings t to
            t / (1 + t - c), about 1 for a jump; None (the default) adds none, and lambda
            is a plain random walk.
        torque_jump: c [-] of the same test on each wheel speed, for a step of its wheel
            torque (a brake applied or released): above c the wheel speed's predicted
            variance grows by the q the test gives and the torque's by q (Iw / dt)^2, the
            torque step that spins the wheel so in one interval. None: the torques are
            plain random walks.
        q_lambda_coasting: lambda's random-walk intensity [1/s] while the tires coast, on
            top of q_lambda: nothing measures lambda then, and a friction change shows
            only when they work again. Weighted by a0^2 / (a0^2 + |dh/dlambda|^2), a0 =
            `coasting_sensitivity` [m/s^2 per unit lambda]: ~1 when lambda's effect on the
            accelerometers is below a0, ~0 when they see it. None: no such walk.

    Example:
        >>> model = NDWheelStateModel(q_torque=3e5, q_lambda=0.1)
        >>> len(model.state_names), model.measurement_names[:2]
        (12, ('omega_f', 'omega_r'))
    """

    vehicle: VehicleParams
    tire: TireParams
    Q: Float[Array, "12 12"]
    R: Float[Array, "5 5"]
    lambda_gate: Float[Array, ""]
    lambda_jump: float | None = eqx.field(static=True)
    q_lambda_coasting: float | None = eqx.field(static=True)
    coasting_sensitivity: float = eqx.field(static=True)
    torque_jump: float | None = eqx.field(static=True)

    def __init__(
        self,
        vehicle: VehicleParams | None = None,
        tire: TireParams | None = None,
        *,
        Q=0.0,
        q_velocity: ScalarLike | None = None,
        q_yaw_rate: ScalarLike | None = None,
        q_wheel: ScalarLike | None = None,
        q_lambda: ScalarLike | None = None,
        q_torque: ScalarLike | None = None,
        R=tuple(DEFAULT_R0[i] for i in _SENSOR_ROWS),
        lambda_gate: ScalarLike = 0.0,
        lambda_jump: float | None = None,
        q_lambda_coasting: float | None = None,
        coasting_sensitivity: float = 0.1,
        torque_jump: float | None = None,
    ):
        self.vehicle = VehicleParams() if vehicle is None else vehicle
        self.tire = BurckhardtParams() if tire is None else tire
        Q = as_noise_density(Q, 12)
        for indices, value in (((0, 1), q_velocity), ((2,), q_yaw_rate), ((7, 8), q_wheel),
                               ((9,), q_lambda), ((10, 11), q_torque)):  # fmt: skip
            if value is not None:
                Q = Q.at[indices, indices].set(value)
        self.Q = as_covariance(Q, 12, "Q", definite=False)
        self.R = as_covariance(R, 5, "R")
        check_positive("lambda_gate", lambda_gate, allow_zero=True)
        self.lambda_gate = jnp.asarray(lambda_gate, float)
        if lambda_jump is not None:
            check_positive("lambda_jump", lambda_jump)
            lambda_jump = float(lambda_jump)
        self.lambda_jump = lambda_jump
        if q_lambda_coasting is not None:
            check_positive("q_lambda_coasting", q_lambda_coasting, allow_zero=True)
            q_lambda_coasting = float(q_lambda_coasting)
        self.q_lambda_coasting = q_lambda_coasting
        check_positive("coasting_sensitivity", coasting_sensitivity)
        self.coasting_sensitivity = float(coasting_sensitivity)
        if torque_jump is not None:
            check_positive("torque_jump", torque_jump)
            torque_jump = float(torque_jump)
        self.torque_jump = torque_jump

    @property
    def state_names(self):
        return WHEEL_STATE_NAMES

    @property
    def input_names(self):
        return ("delta",)

    @property
    def measurement_names(self):
        return WHEEL_MEASUREMENT_NAMES

    @property
    def output_names(self):
        return ND_OUTPUT_NAMES

    def _nd(self, x, u):
        """The 8-state ND model's state and input [delta, omega_f, omega_r] at x, u."""
        return jnp.concatenate([x[_BODY], x[_LAMBDA : _LAMBDA + 1]]), jnp.stack([u[0], x[7], x[8]])

    def forces(self, x: Float[Array, " 12"], u: Float[Array, " 1"]) -> tuple:
        """The tire forces (Fxf, Fyf, Fxr, Fyr) [N] at state x and input u."""
        return nd_terms(*self._nd(x, u), self.vehicle, self.tire)[2]

    def dynamics(self, x, u):
        nd_x, nd_u = self._nd(x, u)
        Sf, Sr, forces = nd_terms(nd_x, nd_u, self.vehicle, self.tire)
        body = nd_body_derivatives(nd_x, nd_u[0], Sf, Sr, forces, self.vehicle)
        p = self.vehicle
        wheels = (-p.Rw * jnp.stack([forces[0], forces[2]]) + x[_TORQUES]) / p.Iw
        return jnp.concatenate([body, wheels, jnp.zeros(3, x.dtype)])

    def measurement(self, x, u):
        _, _, _, ax, ay = planar_accelerations(
            x[0], x[1], x[2], u[0], self.forces(x, u), self.vehicle
        )
        return jnp.stack([x[7], x[8], x[2], ax, ay])

    @property
    def max_step(self):
        return ND_WHEEL_MAX_STEP

    @property
    def noise_discretisation(self):
        # vx, with little noise, is coupled to the noisy wheel torques through the wheel
        # speeds and the slip: the Taylor Qd can be indefinite there at low sample rates.
        return "midpoint"

    def process_noise(self):
        return self.Q

    def continuous_process_noise(self):
        # The continuous-time mode has no jump test and no coasting walk (`adaptive_noise`):
        # lambda walks there at the coasting rate all the time, as the default did before.
        if self.q_lambda_coasting is None:
            return self.Q
        return self.Q.at[_LAMBDA, _LAMBDA].max(self.q_lambda_coasting)

    def measurement_noise(self):
        return self.R

    def outputs(self, x, u):
        return jnp.stack([x[0], x[1], x[2], *self.forces(x, u), x[_LAMBDA]])

    def is_plausible(self, x):
        return (
            nd_is_plausible(self._nd(x, jnp.zeros(1, x.dtype))[0])
            & jnp.all(jnp.abs(x[_WHEELS]) < 1e4)
            & jnp.all(jnp.abs(x[_TORQUES]) < _MAX_TORQUE)
        )

    def state_bounds(self):
        lo, hi = nd_state_bounds()
        free = np.full(2, np.inf)
        return (np.concatenate([lo[:7], -free, lo[7:], -free]),
                np.concatenate([hi[:7], free, hi[7:], free]))  # fmt: skip

    def gain_scale(self, x, P, u, present):
        # While the tires barely work (coasting) lambda's sensitivity dh/dlambda ~ mu'(0) s
        # is set by a slip estimate that is mostly noise: the plain gain then takes
        # information that is not there and, as the slip's error also drives the innovation,
        # pulls lambda down (the errors-in-variables attenuation; docs/model.md,
        # "Smoothing"). The factor is lambda's reliability ratio, signal^2 / (signal^2 +
        # k^2 spread^2), with the sensitivity's spread from P.
        def sensitivity(x):
            return jax.jvp(lambda x: self.measurement(x, u), (x,), (_unit(x, _LAMBDA),))[1]

        # Its derivative along the states h depends on: 9 directions. Lambda's own is left
        # out (zero for the Burckhardt forces, which are linear in it), and h does not see
        # the torques.
        H_lam = sensitivity(x)
        directions = jnp.eye(x.shape[0], dtype=x.dtype)[_SENSITIVE, :]
        C = jax.vmap(lambda v: jax.jvp(sensitivity, (x,), (v,))[1], out_axes=1)(directions)
        P_sub = P[np.ix_(_SENSITIVE, _SENSITIVE)]
        w = jnp.where(present, 1.0 / jnp.diag(self.R), 0.0)
        signal = jnp.sum(w * H_lam**2)
        spread = jnp.sum(w * jnp.einsum("mi,ij,mj->m", C, P_sub, C))
        total = signal + self.lambda_gate**2 * spread
        factor = jnp.where(total > 0, signal / jnp.where(total > 0, total, 1.0), 1.0)
        return jnp.ones_like(x).at[_LAMBDA].set(factor)

    def adaptive_noise(self, x, P, u, dt, meas, info, chol):
        # A friction change is a jump of lambda, which its small random walk cannot follow.
        # The score of this sample's innovation y along lambda's sensitivity h tests for one
        # (`_jump_variance`); above the threshold the prediction widens by what the
        # innovation shows, and not at all below it.
        extra = jnp.zeros((x.shape[0],) * 2, x.dtype)
        if self.lambda_jump is not None:
            q = _jump_variance(meas.H[:, _LAMBDA], chol, info.innovation, self.lambda_jump)
            extra = extra.at[_LAMBDA, _LAMBDA].set(q)
        # While the tires coast nothing measures lambda, and a change there shows only when
        # they work again: its variance grows by the walk q_lambda_coasting, weighted by
        # a0^2 / (a0^2 + |dh/dlambda|^2) (1 coasting, ~0 while the accelerometers see it).
        if self.q_lambda_coasting is not None:
            sensitivity2 = jnp.sum(meas.H[:, _LAMBDA] ** 2)
            a0_squared = self.coasting_sensitivity**2
            walk = dt * self.q_lambda_coasting * a0_squared / (a0_squared + sensitivity2)
            extra = extra.at[_LAMBDA, _LAMBDA].add(walk)
        # A wheel torque's step (a brake applied or released) is invisible to h, which does
        # not depend on the torques: it shows as the wheel speed running away from its
        # prediction, 0.2 rad/s a sample for the thesis' release at 1 kHz against the
        # noise's 0.1, so the score along the wheel speed's sensitivity crosses the
        # threshold a few samples after the step. The variance q it asks for on the wheel
        # speed is then also given to the torque that would have spun it so in one interval,
        # q (Iw / dt)^2: the torque's walk can stay small where the torques hold still.
        if self.torque_jump is not None:
            lever2 = jnp.where(dt > 0, (self.vehicle.Iw / jnp.where(dt > 0, dt, 1.0)) ** 2, 0.0)
            for wheel, torque in ((7, 10), (8, 11)):
                q = _jump_variance(meas.H[:, wheel], chol, info.innovation, self.torque_jump)
                extra = extra.at[wheel, wheel].add(q).at[torque, torque].add(q * lever2)
        if self.lambda_jump is None and self.q_lambda_coasting is None and self.torque_jump is None:
            return None
        return extra


def _jump_variance(h, chol, innovation, threshold):
    """The variance that a jump along sensitivity h (m,) needs to explain the innovation.

    t = (h' S^-1 y)^2 / (h' S^-1 h) is chi-square(1) while nothing jumps. A variance q along
    h turns it into t / (1 + q h' S^-1 h); q = (t - c) / (h' S^-1 h) above the threshold c
    leaves t / (1 + t - c), about 1 for a jump. 0 below c, or where h is zero.
    """
    S_inv_h = cho_solve_unrolled(chol, h[:, None])[:, 0]
    information = h @ S_inv_h
    positive = information > 0
    safe = jnp.where(positive, information, 1.0)
    t = (innovation @ S_inv_h) ** 2 / safe
    return jnp.where(positive, jnp.maximum(t - threshold, 0.0) / safe, 0.0)


def _unit(x, i):
    return jnp.zeros_like(x).at[i].set(1.0)
