"""The linear stochastic (LS) design model: 17 states, tire forces as random walks.

Thesis section 3.1, eqs (44)-(54), initial values eqs (66)-(68). State
[vx, vy, r, omega_f, omega_r, Fxf, Fxf', Fxf'', Fyf, Fyf', Fyf'', Fxr, Fxr', Fxr'',
Fyr, Fyr', Fyr''] in SI units (m/s, rad/s, N, N/s, N/s^2); inputs u1 = [delta, Tb];
measurements [r, omega_f, omega_r, ax, ay]. The body and wheel equations are the plant's
(`vehicle.body`) with the force states in place of the tire model; each force is a triple
integrator f0' = f1, f1' = f2, f2' = w.

With the thesis' Q0 = 0.1 I(17) no measurement depends on vx or vy except through the
dynamics, so initial offsets in vx, vy persist, and after the inputs are released at 1.8 s
the front/rear lateral-force split drifts (their sum is what ay sees). That is the thesis'
setting, reproduced honestly; `vke tune` fixes it by gradient.
"""

import jax.numpy as jnp
import numpy as np

from ..._checks import as_covariance, as_noise_density
from ..._types import Array, Float, ScalarLike
from ...vehicle.body import planar_accelerations, wheel_accelerations
from ...vehicle.params import DEFAULT_R0, VehicleParams
from ..ekf import AbstractDesignModel, select_signals
from ._record import sensor_record

LS_STATE_NAMES = (
    "vx", "vy", "r", "omega_f", "omega_r",
    "Fxf", "Fxf_d", "Fxf_dd", "Fyf", "Fyf_d", "Fyf_dd",
    "Fxr", "Fxr_d", "Fxr_dd", "Fyr", "Fyr_d", "Fyr_dd",
)  # fmt: skip
FORCE_INDEX = (5, 8, 11, 14)
LS_OUTPUT_NAMES = ("vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr")
THESIS_Q0 = 0.1
THESIS_P0 = 1e6


class LinearStochasticModel(AbstractDesignModel):
    """The thesis' LS design model (17 states).

    Attributes:
        vehicle: vehicle parameters (only m, Lf, Lr, Iz, Rw, Iw, Kb are used).
        Q: (17, 17) spectral density of the process noise, L = I (thesis: 0.1 I(17)).
        R: (5, 5) per-sample measurement covariance (thesis: diag(1e-5, .1, .1, .01, .01)).

    Example:
        >>> model = LinearStochasticModel.thesis()
        >>> x0, P0 = ls_initial_state(0.1)
    """

    vehicle: VehicleParams
    Q: Float[Array, "17 17"]
    R: Float[Array, "5 5"]

    def __init__(self, vehicle: VehicleParams | None = None, Q=THESIS_Q0, R=DEFAULT_R0):
        self.vehicle = VehicleParams() if vehicle is None else vehicle
        self.Q = as_noise_density(Q, 17)
        self.R = as_covariance(R, 5, "R")

    @classmethod
    def thesis(cls) -> "LinearStochasticModel":
        """The thesis' settings: Q0 = 0.1 I(17), R0 of section 6."""
        return cls()

    @property
    def state_names(self):
        return LS_STATE_NAMES

    @property
    def input_names(self):
        return ("delta", "Tb")

    @property
    def measurement_names(self):
        return ("r", "omega_f", "omega_r", "ax", "ay")

    @property
    def output_names(self):
        return LS_OUTPUT_NAMES

    def _forces(self, x):
        return tuple(x[i] for i in FORCE_INDEX)

    def dynamics(self, x, u):
        vx, vy, r = x[0], x[1], x[2]
        delta, Tb = u[0], u[1]
        forces = self._forces(x)
        vx_dot, vy_dot, r_dot, _, _ = planar_accelerations(vx, vy, r, delta, forces, self.vehicle)
        wf_dot, wr_dot = wheel_accelerations(forces[0], forces[2], Tb, self.vehicle)
        chains = []
        for i in FORCE_INDEX:
            chains += [x[i + 1], x[i + 2], jnp.zeros_like(x[i])]
        return jnp.stack([vx_dot, vy_dot, r_dot, wf_dot, wr_dot, *chains])

    def measurement(self, x, u):
        _, _, _, ax, ay = planar_accelerations(
            x[0], x[1], x[2], u[0], self._forces(x), self.vehicle
        )
        return jnp.stack([x[2], x[3], x[4], ax, ay])

    def process_noise(self):
        return self.Q

    def propagate_covariance(self, A, P, G, h):
        # A = [[A_bb, A_bf], [0, N]]: the 5 body rows (b) depend on the state, the 12 force
        # rows (f) are four triple integrators (N, a shift within each chain) whatever the
        # state. So Phi_fb = 0 and Phi_ff = I + N h + (N h)^2/2 is known, and no product
        # needs the dense 17x17 Phi: ~2x fewer flops than the dense form. (Dense products
        # with the constant N, not shifts by reshaping: their derivatives are dots too,
        # which keeps the gradient program as fast as the dense one.)
        if self.noise_discretisation != "taylor":
            return None  # written for the Taylor Qd only: the dense form does the others
        k = _BODY
        N, N2 = jnp.asarray(_CHAIN_SHIFT, A.dtype), jnp.asarray(_CHAIN_SHIFT_SQUARED, A.dtype)
        Ah_bb, Ah_bf = A[:k, :k] * h, A[:k, k:] * h
        Phi_bb = jnp.eye(k, dtype=A.dtype) + Ah_bb + 0.5 * Ah_bb @ Ah_bb
        Phi_bf = Ah_bf + 0.5 * (Ah_bb @ Ah_bf + (Ah_bf @ N) * h)
        Phi_ff = jnp.eye(N.shape[0], dtype=A.dtype) + N * h + N2 * (0.5 * h * h)
        M_b = Phi_bb @ P[:k] + Phi_bf @ P[k:]  # rows b of Phi P
        M_f = Phi_ff @ P[k:]  # rows f of Phi P
        P_bb = M_b[:, :k] @ Phi_bb.T + M_b[:, k:] @ Phi_bf.T
        P_bf = M_b[:, k:] @ Phi_ff.T
        P_ff = M_f[:, k:] @ Phi_ff.T
        AG = jnp.concatenate([A[:k] @ G, N @ G[k:]])
        Qd = G * h + 0.5 * h * h * (AG + AG.T)
        P_next = jnp.block([[P_bb, P_bf], [P_bf.T, P_ff]]) + Qd
        zeros = jnp.zeros((N.shape[0], k), A.dtype)
        return P_next, jnp.block([[Phi_bb, Phi_bf], [zeros, Phi_ff]])

    def measurement_noise(self):
        return self.R

    def outputs(self, x, u):
        return jnp.stack([x[0], x[1], x[2], *self._forces(x)])

    def is_plausible(self, x):
        return (x[0] > 0.0) & (x[0] < 1e3) & (jnp.abs(x[1]) < 1e3)

    def signals(
        self, delta: Float[Array, " T"], Tb: Float[Array, " T"] | None, z: Float[Array, "T 5"]
    ) -> tuple[Float[Array, "T 2"], Float[Array, "T 5"]]:
        """Filter inputs and measurements from sensor data: u1 = [delta, Tb], all of z.

        Raises:
            ValueError: when no brake torque is given (the LS design needs it; use the ND
                filter without a torque sensor).
        """
        if Tb is None:
            raise ValueError(
                "the LS filter needs the brake torque Tb as an input (thesis eq (9)); "
                "without a torque signal use the ND filter."
            )
        return select_signals(self, sensor_record(delta, Tb, z))


_BODY = 5  # vx, vy, r, omega_f, omega_r; then the four force chains (f, f', f'')


# N of the force states: f' = f1, f1' = f2, f2' = w in each of the four chains.
_CHAIN_SHIFT = np.kron(np.eye(4), np.eye(3, k=1))
_CHAIN_SHIFT_SQUARED = _CHAIN_SHIFT @ _CHAIN_SHIFT


def ls_initial_state(
    e: ScalarLike,
    *,
    vx0: ScalarLike = 25.0,
    omega_f0: ScalarLike | None = None,
    omega_r0: ScalarLike | None = None,
    P0: ScalarLike = THESIS_P0,
    Rw: ScalarLike = 0.33,
) -> tuple[Float[Array, " 17"], Float[Array, "17 17"]]:
    """The thesis' LS prior, eq (66): x0 = [vx0 - e, e, e, wf0, wr0, 0, ..., 0], P0 = 1e6 I.

    Args:
        e: initial-state offset [m/s, m/s, rad/s].
        vx0: true initial speed [m/s]; omega_f0, omega_r0: wheel speeds (default vx0/Rw).
        P0: prior variance (scalar, times I(17)).

    Returns:
        (x0 (17,), P0 (17, 17)).
    """
    wf0 = vx0 / Rw if omega_f0 is None else omega_f0
    wr0 = vx0 / Rw if omega_r0 is None else omega_r0
    head = jnp.stack([jnp.asarray(v, float) for v in (vx0 - e, e, e, wf0, wr0)])
    x0 = jnp.concatenate([head, jnp.zeros(12)])
    return x0, jnp.asarray(P0, float) * jnp.eye(17)
