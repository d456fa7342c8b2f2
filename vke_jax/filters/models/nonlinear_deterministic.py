"""The nonlinear deterministic (ND) design model: 8 states, the Burckhardt tire model inside.

Thesis section 3.2, eqs (55)-(65), initial values eqs (69)-(70). State
x = [vx, vy, r, z_s, z_s_dot, theta, theta_dot, lambda] (the thesis' eq (56) order) in
[m/s, m/s, rad/s, m, m/s, rad, rad/s, -]; inputs u2 = [delta, omega_f_meas, omega_r_meas]
(no brake torque); measurements [r, ax, ay] (the wheel-speed rows carry no information
once the wheel speeds are inputs). The dynamics are the plant's own body, suspension and
tire functions (`vke_jax.vehicle`), with lambda_dot = 0: the physics exists once.

Process noise: the thesis uses none (eq (61)). `NonlinearDeterministicModel(q_lambda=...)`
adds a random walk on lambda (and `Q=` any diagonal/matrix on the other states), which lets
the filter follow a change of road friction.
"""

import abc

import jax.numpy as jnp
import numpy as np

from ..._checks import as_covariance, as_noise_density
from ..._types import Array, Float, ScalarLike
from ...vehicle.body import (
    heave_pitch_accelerations,
    normal_loads,
    planar_accelerations,
    suspension_forces,
)
from ...vehicle.params import DEFAULT_R0, BurckhardtParams, VehicleParams
from ...vehicle.tire import TireParams, tire_forces
from ..ekf import AbstractDesignModel, select_signals
from ._record import sensor_record

ND_STATE_NAMES = ("vx", "vy", "r", "z_s", "z_s_dot", "theta", "theta_dot", "lam")
ND_OUTPUT_NAMES = ("vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr", "lam")
ND_MEASURED = (0, 3, 4)  # rows r, ax, ay of the 5-sensor vector z
THESIS_P0 = 1e6
THESIS_LAMBDA0 = 1.1
# Physical bounds of the ND states for `state_bounds` [m, m/s, rad, rad/s, -]: |z_s| within
# the suspension travel, |theta| (11 deg), the rates, and lambda within (ice, dry road].
ND_BOUNDS = {"z_s": 0.2, "z_s_dot": 2.0, "theta": 0.2, "theta_dot": 2.0, "lam": (0.02, 1.5)}


ND_INPUT_NAMES = ("delta", "omega_f", "omega_r")
ND_MEASUREMENT_NAMES = ("r", "ax", "ay")


class AbstractNDModel(AbstractDesignModel):
    """The ND family: the plant's body and Burckhardt tires with the wheel speeds as inputs.

    Inputs u2 = [delta, omega_f_meas, omega_r_meas] (no brake torque; the wheel speeds
    carry their sensor noise, the steer angle is taken as exact), measurements [r, ax, ay],
    states starting [vx, vy, r] and ending with lambda. Concrete models give the states
    (`state_names`), the tire forces at a state (`forces`) and the dynamics.

    Attributes:
        vehicle, tire: the parameters the filter believes (default: the true ones); the
            tire law as `tire_forces` takes it (Burckhardt, Magic Formula, or a pair).
        Q: (n, n) process-noise spectral density (thesis: 0).
        R: (3, 3) per-sample covariance of [r, ax, ay] (thesis: diag(1e-5, .01, .01)).
        wheel_speed_noise: (2, 2) covariance of the measured wheel speeds [rad^2/s^2], or
            None (exact inputs, as the thesis has them).

    Args:
        q_lambda: shortcut for Q[n-1, n-1], the random-walk intensity of lambda [1/s].
    """

    vehicle: VehicleParams
    tire: TireParams
    Q: Float[Array, "n n"]
    R: Float[Array, "3 3"]
    wheel_speed_noise: Float[Array, "2 2"] | None

    def __init__(
        self,
        vehicle: VehicleParams | None = None,
        tire: TireParams | None = None,
        *,
        Q=0.0,
        q_lambda: ScalarLike | None = None,
        R=tuple(DEFAULT_R0[i] for i in ND_MEASURED),
        wheel_speed_noise=DEFAULT_R0[1:3],
    ):
        n = len(self.state_names)
        self.vehicle = VehicleParams() if vehicle is None else vehicle
        self.tire = BurckhardtParams() if tire is None else tire
        Q = as_noise_density(Q, n)
        if q_lambda is not None:
            Q = Q.at[n - 1, n - 1].set(q_lambda)
        self.Q = as_covariance(Q, n, "Q", definite=False)
        self.R = as_covariance(R, 3, "R")
        self.wheel_speed_noise = (
            None
            if wheel_speed_noise is None
            else as_covariance(wheel_speed_noise, 2, "wheel_speed_noise", definite=False)
        )

    @abc.abstractmethod
    def forces(self, x: Float[Array, " n"], u: Float[Array, " 3"]) -> tuple:
        """The tire forces (Fxf, Fyf, Fxr, Fyr) [N] at state x and input u."""

    @property
    def input_names(self):
        return ND_INPUT_NAMES

    @property
    def measurement_names(self):
        return ND_MEASUREMENT_NAMES

    def measurement(self, x, u):
        _, _, _, ax, ay = planar_accelerations(
            x[0], x[1], x[2], u[0], self.forces(x, u), self.vehicle
        )
        return jnp.stack([x[2], ax, ay])

    def process_noise(self):
        return self.Q

    def measurement_noise(self):
        return self.R

    def input_noise(self):
        if self.wheel_speed_noise is None:
            return None
        # u2 = [delta, omega_f, omega_r]: the steer angle is taken as exact.
        return jnp.zeros((3, 3)).at[1:, 1:].set(self.wheel_speed_noise)

    def outputs(self, x, u):
        return jnp.stack([x[0], x[1], x[2], *self.forces(x, u), x[-1]])

    def signals(
        self, delta: Float[Array, " T"], Tb: Float[Array, " T"] | None, z: Float[Array, "T 5"]
    ) -> tuple[Float[Array, "T 3"], Float[Array, "T 3"]]:
        """Filter inputs u2 = [delta, omega_f_meas, omega_r_meas] and measurements
        [r, ax, ay] from the 5-sensor record z; Tb is not used."""
        return select_signals(self, sensor_record(delta, None, z))


class NonlinearDeterministicModel(AbstractNDModel):
    """The thesis' ND design model (8 states) with an optional process noise.

    Attributes and arguments: those of `AbstractNDModel`, with n = 8 (Q[7, 7] is lambda's).

    Example:
        >>> model = NonlinearDeterministicModel(q_lambda=1e-3)
        >>> x0, P0 = nd_initial_state(0.1)
    """

    @property
    def state_names(self):
        return ND_STATE_NAMES

    @property
    def output_names(self):
        return ND_OUTPUT_NAMES

    def _terms(self, x, u):
        return nd_terms(x, u, self.vehicle, self.tire)

    def forces(self, x, u):
        return self._terms(x, u)[2]

    def dynamics(self, x, u):
        return nd_dynamics(x, u, self.vehicle, self.tire)

    def is_plausible(self, x):
        return nd_is_plausible(x)

    def state_bounds(self):
        return nd_state_bounds()


def nd_terms(x, u, vehicle: VehicleParams, tire: TireParams):
    """Suspension forces (Sf, Sr) [N] and tire forces (Fxf, Fyf, Fxr, Fyr) [N] of the
    8-state ND model at state x (8,) and input u = [delta, omega_f, omega_r] (3,)."""
    vx, vy, r, zs, zs_dot, theta, theta_dot, lam = x
    delta, omega_f, omega_r = u[0], u[1], u[2]
    Sf, Sr = suspension_forces(zs, theta, zs_dot, theta_dot, vehicle)
    Fzf, Fzr = normal_loads(Sf, Sr, vehicle)
    forces = tire_forces(vx, vy, r, omega_f, omega_r, delta, Fzf, Fzr, lam, vehicle, tire)
    return Sf, Sr, forces


def nd_dynamics(x, u, vehicle: VehicleParams, tire: TireParams) -> Float[Array, " 8"]:
    """x_dot (8,) of the ND model (lambda_dot = 0) at state x (8,) and input u (3,)."""
    Sf, Sr, forces = nd_terms(x, u, vehicle, tire)
    body = nd_body_derivatives(x, u[0], Sf, Sr, forces, vehicle)
    return jnp.concatenate([body, jnp.zeros_like(x[7:])])


def nd_body_derivatives(
    x, delta, Sf, Sr, forces: tuple, vehicle: VehicleParams
) -> Float[Array, " 7"]:
    """d/dt of [vx, vy, r, z_s, z_s_dot, theta, theta_dot] (7,) at the ND state x (8,),
    steer delta [rad], suspension forces Sf, Sr [N] and tire forces (Fxf, Fyf, Fxr, Fyr) [N]
    (`nd_terms`)."""
    vx_dot, vy_dot, r_dot, _, _ = planar_accelerations(x[0], x[1], x[2], delta, forces, vehicle)
    zs_ddot, theta_ddot = heave_pitch_accelerations(Sf, Sr, delta, forces, vehicle)
    return jnp.stack([vx_dot, vy_dot, r_dot, x[4], zs_ddot, x[6], theta_ddot])


def nd_is_plausible(x) -> Array:
    """The ND divergence check on the 8 states [vx, vy, r, z_s, z_s_dot, theta, theta_dot,
    lam]."""
    # Far outside these the tire model is evaluated where it means nothing (negative
    # normal loads, a car faster than 1 km/s, friction 100x the road's).
    return (
        (x[0] > 0.0)
        & (x[0] < 1e3)
        & (jnp.abs(x[1]) < 1e3)
        & (jnp.abs(x[3]) < 10.0)
        & (jnp.abs(x[5]) < 10.0)
        & (jnp.abs(x[7]) < 100.0)
    )


def nd_state_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(lo (8,), hi (8,)): the ND states' physical ranges (`ND_BOUNDS`), +-inf on vx, vy, r."""
    # A passenger car's suspension travel and pitch, their rates, and a friction scale
    # between ice and the best dry road. NumPy constants: the core skips the unbounded
    # states at trace time.
    b = ND_BOUNDS
    lo = np.array([-np.inf] * 3 + [-b["z_s"], -b["z_s_dot"], -b["theta"], -b["theta_dot"]]
                  + [b["lam"][0]])  # fmt: skip
    hi = np.array([np.inf] * 3 + [b["z_s"], b["z_s_dot"], b["theta"], b["theta_dot"]]
                  + [b["lam"][1]])  # fmt: skip
    return lo, hi


def nd_initial_state(
    e: ScalarLike,
    *,
    vx0: ScalarLike = 25.0,
    lam0: ScalarLike = THESIS_LAMBDA0,
    P0: ScalarLike = THESIS_P0,
    suspension_P0: ScalarLike | None = None,
) -> tuple[Float[Array, " 8"], Float[Array, "8 8"]]:
    """The thesis' ND prior, eq (69): x0 = [vx0 - e, e, e, 0, 0, 0, 0, 1.1], P0 = 1e6 I(8).

    Args:
        e: initial-state offset. vx0: true initial speed [m/s]. lam0: initial lambda.
        P0: prior variance of vx, vy, r, lambda (and of all states unless
            `suspension_P0` is given) [SI units squared].
        suspension_P0: prior variance of z_s, z_s_dot, theta, theta_dot [m^2, m^2/s^2,
            rad^2, rad^2/s^2]; None uses P0 (the thesis).

    Returns:
        (x0 (8,), P0 (8, 8)).
    """
    x0 = jnp.stack([jnp.asarray(v, float) for v in (vx0 - e, e, e, 0.0, 0.0, 0.0, 0.0, lam0)])
    big = jnp.asarray(P0, float)
    sus = big if suspension_P0 is None else jnp.asarray(suspension_P0, float)
    return x0, jnp.diag(jnp.stack([big, big, big, sus, sus, sus, sus, big]))
