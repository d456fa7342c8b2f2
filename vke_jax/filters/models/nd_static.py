"""The ND design model with static load transfer: 4 states, no suspension (thesis ch. V).

The future work of the thesis' Chapter V: "use an approximate theory of static analysis to
calculate the normal forces ... we suppose no vertical motion using a balance of moments ...
we are not going to calculate the suspension states zs, zs_dot, theta and theta_dot, for
this reason, the algorithm is going to be faster."

State x = [vx, vy, r, lambda] [m/s, m/s, rad/s, -]; inputs, measurements, noise and tire
law as the 8-state ND model (`nonlinear_deterministic`). The normal loads are those of the
suspension at rest under the current tire forces: with zs_ddot = theta_ddot = 0 and the rates
zero, eqs (6)-(7) give Sf + Sr = 0 and M - Lf Sf + Lr Sr = 0 (M the tire forces' pitching
moment of eq (7), with the plant's sign convention), so Sf = -Sr = M / (Lf + Lr), and eqs
(13)-(14) give the loads. M depends on the forces, which depend on the loads; the Burckhardt
forces are proportional to the normal load (F = mu(s)/s Fz [sx, sy] with slips that do not
depend on Fz), so M is affine in the transfer and the balance has a closed form from one
tire evaluation at unit loads (`static_forces`). A tire law whose forces are not linear in
the load would need a fixed-point solve here instead.
The physics is the plant's own (`vehicle.body`, `vehicle.tire`).
"""

import jax.numpy as jnp
import numpy as np

from ...vehicle.body import heave_pitch_accelerations, normal_loads, planar_accelerations
from ...vehicle.tire import is_load_linear, tire_forces
from .nonlinear_deterministic import ND_BOUNDS, AbstractNDModel

ND_STATIC_STATE_NAMES = ("vx", "vy", "r", "lam")
ND_STATIC_OUTPUT_NAMES = ("vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr", "lam")


def static_forces(vx, vy, r, omega_f, omega_r, delta, lam, vehicle, tire):
    """Tire forces (Fxf, Fyf, Fxr, Fyr) [N] at the normal loads of the static pitch balance.

    With the forces per unit load f_f (front) and f_r (rear), the tire moment of eq (7) is
    M = a_f Fzf + a_r Fzr (a_f, a_r: the moments of the unit-load forces). The balance
    Sf = M / (Lf + Lr) with Fzf = Fzf0 - Sf, Fzr = Fzr0 + Sf (eqs (13)-(14), Sr = -Sf) then
    gives Sf = (a_f Fzf0 + a_r Fzr0) / (Lf + Lr + a_f - a_r).

    Args:
        vx, vy [m/s], r [rad/s], omega_f, omega_r [rad/s], delta [rad], lam [-]: as
            `tire_forces`. vehicle, tire: the parameters.
    """
    if not is_load_linear(tire):
        raise ValueError(
            "the static-load-transfer ND model (nd_static) solves the pitch balance in closed "
            "form, which needs tire forces proportional to the normal load (Burckhardt); "
            "Magic Formula forces are not. Use the 8-state ND model ('nd') with a Magic "
            "Formula tire, whose loads come from its suspension states."
        )
    p = vehicle
    Fzf0, Fzr0 = normal_loads(0.0, 0.0, p)
    unit = tire_forces(vx, vy, r, omega_f, omega_r, delta, 1.0, 1.0, lam, p, tire)
    zero = jnp.zeros_like(unit[0])
    # eq (7) at rest with no suspension force: Ip theta_ddot is the tire moment.
    a_f = heave_pitch_accelerations(0.0, 0.0, delta, (unit[0], unit[1], zero, zero), p)[1] * p.Ip
    a_r = heave_pitch_accelerations(0.0, 0.0, delta, (zero, zero, unit[2], unit[3]), p)[1] * p.Ip
    Sf = (a_f * Fzf0 + a_r * Fzr0) / (p.Lf + p.Lr + a_f - a_r)
    Fzf, Fzr = normal_loads(Sf, -Sf, p)
    return unit[0] * Fzf, unit[1] * Fzf, unit[2] * Fzr, unit[3] * Fzr


class NDStaticModel(AbstractNDModel):
    """The ND design model with static load transfer (4 states) and optional process noise.

    Attributes and arguments: those of `AbstractNDModel`, with n = 4 (Q[3, 3] is lambda's).

    Example:
        >>> model = NDStaticModel(q_lambda=0.01)
        >>> model.state_names
        ('vx', 'vy', 'r', 'lam')
    """

    @property
    def state_names(self):
        return ND_STATIC_STATE_NAMES

    @property
    def output_names(self):
        return ND_STATIC_OUTPUT_NAMES

    def forces(self, x, u):
        return static_forces(x[0], x[1], x[2], u[1], u[2], u[0], x[3], self.vehicle, self.tire)

    def dynamics(self, x, u):
        vx_dot, vy_dot, r_dot, _, _ = planar_accelerations(
            x[0], x[1], x[2], u[0], self.forces(x, u), self.vehicle
        )
        return jnp.stack([vx_dot, vy_dot, r_dot, jnp.zeros_like(x[3])])

    def is_plausible(self, x):
        return (x[0] > 0.0) & (x[0] < 1e3) & (jnp.abs(x[1]) < 1e3) & (jnp.abs(x[3]) < 100.0)

    def state_bounds(self):
        lo, hi = ND_BOUNDS["lam"]
        return np.array([-np.inf] * 3 + [lo]), np.array([np.inf] * 3 + [hi])
