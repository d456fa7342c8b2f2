"""vke_jax: vehicle state and tire-force estimation as differentiable simulation in JAX.

Importing vke_jax ENABLES FLOAT64 in JAX (`jax_enable_x64 = True`): the filters' covariances
span 1e-5 to 1e6 and need it. This is the only thing that happens on import.
"""

import jax

jax.config.update("jax_enable_x64", True)

from .maneuvers import (  # noqa: E402
    MANEUVERS,
    AbstractManeuver,
    FrictionRamp,
    FrictionStep,
    SineWithDwell,
    StepSteer,
    TabulatedManeuver,
    ThesisManeuver,
)
from .sensors import DEFAULT_R0, SENSOR_NAMES, sample_sensors, true_measurements  # noqa: E402
from .vehicle.params import ROAD_SURFACES, BurckhardtParams, VehicleParams  # noqa: E402
from .vehicle.plant import (  # noqa: E402
    FORCE_NAMES,
    MIN_SPEED,
    STATE_NAMES,
    PlantOutputs,
    SolverStats,
    Trajectory,
    initial_state,
    plant_dynamics,
    sample_times,
    simulate,
)
from .vehicle.tire import axle_slip, burckhardt_mu, burckhardt_mu_over_s, tire_forces  # noqa: E402

__version__ = "0.1.0"
