"""The zero-slip kinematic estimator (thesis eq (43)) as an estimator: vx, vy only."""

import equinox as eqx
import jax.numpy as jnp

from .._types import Array, Float
from ..filters.models.kinematic import kinematic_estimate
from ..vehicle.params import VehicleParams
from ..vehicle.plant import Trajectory
from ._base import AbstractEstimator, EstimatorRun, record_signals


class KinematicEstimator(AbstractEstimator):
    """vx, vy from the wheel speeds, the steer angle and the yaw rate assuming zero slip.

    It has no design model, no covariance and no prior; it never diverges.

    Attributes:
        name, label, color: registry key, legend text, matplotlib colour (static).
        vehicle: the parameters of eq (43) (Rw, Lf, Lr).
    """

    name: str = eqx.field(static=True, default="kinematic")
    label: str = eqx.field(static=True, default="kinematic")
    color: str = eqx.field(static=True, default="tab:green")
    description: str = eqx.field(static=True, default="eq 43")
    vehicle: VehicleParams | None = None
    model: None = None

    @property
    def signal_names(self):
        return ("delta", "omega_f", "omega_r", "r")

    @property
    def input_names(self):
        return ("delta", "omega_f", "omega_r")

    @property
    def reported(self):
        return ("vx", "vy")

    def run(self, ts, signals, x0=None, P0=None, *, continuous=None) -> EstimatorRun:
        vxy = kinematic_estimate(
            jnp.asarray(signals["delta"]), jnp.asarray(signals["omega_f"]),
            jnp.asarray(signals["omega_r"]), jnp.asarray(signals["r"]), self.vehicle,
        )  # fmt: skip
        T = vxy.shape[0]
        estimate = jnp.concatenate([vxy, jnp.full((T, 5), jnp.nan)], axis=-1)
        nan = jnp.full((T,), jnp.nan)
        return EstimatorRun(estimate, jnp.full_like(estimate, jnp.nan), jnp.array(False), nan,
                            nan, None)  # fmt: skip

    def offset_prior(self, e, traj, *, continuous=False):
        return None, None

    def log_prior(self, first_row, **start):
        return None, None


KINEMATIC = KinematicEstimator()


def run_kinematic(traj: Trajectory, z: Float[Array, "T 5"]) -> EstimatorRun:
    """The zero-slip kinematic estimator (eq (43)) on sensor record z (T, 5)."""
    return KINEMATIC.run(traj.ts, record_signals(traj, z))
