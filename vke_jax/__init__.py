"""vke_jax: vehicle state and tire-force estimation as differentiable simulation in JAX.

Importing vke_jax ENABLES FLOAT64 in JAX (`jax_enable_x64 = True`): the filters' covariances
span 1e-5 to 1e6 and need it. This is the only thing that happens on import.
"""

import jax

jax.config.update("jax_enable_x64", True)

from ._constants import ESTIMATE_NAMES, WINDOW  # noqa: E402
from .compilation_cache import enable_compilation_cache  # noqa: E402
from .estimators import (  # noqa: E402
    DEFAULT_ND_OPTIONS,
    AbstractEstimator,
    EstimatorRun,
    FilterEstimator,
    KinematicEstimator,
    default_nd_model,
    estimator_names,
    get_estimator,
    register_estimator,
    run_kinematic,
    run_ls,
    run_nd,
    truth_of,
)
from .filters.ekf import (  # noqa: E402
    AbstractDesignModel,
    FilterOptions,
    FilterResult,
    predict,
    run_filter,
    update,
)
from .filters.models.kinematic import kinematic_estimate  # noqa: E402
from .filters.models.linear_stochastic import LinearStochasticModel, ls_initial_state  # noqa: E402
from .filters.models.nonlinear_deterministic import (  # noqa: E402
    NonlinearDeterministicModel,
    nd_initial_state,
)
from .vehicle.maneuvers import (  # noqa: E402
    MANEUVERS,
    AbstractManeuver,
    FrictionRamp,
    FrictionStep,
    SineWithDwell,
    StepSteer,
    TabulatedManeuver,
    ThesisManeuver,
)
from .vehicle.params import (  # noqa: E402
    DEFAULT_R0,
    ROAD_SURFACES,
    SENSOR_NAMES,
    BurckhardtParams,
    VehicleParams,
)  # noqa: E402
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
from .vehicle.sensors import (  # noqa: E402
    sample_sensors,
    smooth_wheel_speeds,
    true_measurements,
)
from .vehicle.tire import axle_slip, burckhardt_mu, burckhardt_mu_over_s, tire_forces  # noqa: E402
from .workflows.reproduction import reproduce, summarize  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "AbstractDesignModel",
    "AbstractEstimator",
    "EstimatorRun",
    "FilterEstimator",
    "KinematicEstimator",
    "WINDOW",
    "estimator_names",
    "get_estimator",
    "register_estimator",
    "AbstractManeuver",
    "BurckhardtParams",
    "DEFAULT_ND_OPTIONS",
    "DEFAULT_R0",
    "ESTIMATE_NAMES",
    "FORCE_NAMES",
    "FilterOptions",
    "FilterResult",
    "FrictionRamp",
    "FrictionStep",
    "LinearStochasticModel",
    "MANEUVERS",
    "MIN_SPEED",
    "NonlinearDeterministicModel",
    "PlantOutputs",
    "ROAD_SURFACES",
    "SENSOR_NAMES",
    "STATE_NAMES",
    "SineWithDwell",
    "SolverStats",
    "StepSteer",
    "TabulatedManeuver",
    "ThesisManeuver",
    "Trajectory",
    "VehicleParams",
    "axle_slip",
    "burckhardt_mu",
    "burckhardt_mu_over_s",
    "default_nd_model",
    "enable_compilation_cache",
    "initial_state",
    "kinematic_estimate",
    "ls_initial_state",
    "nd_initial_state",
    "plant_dynamics",
    "predict",
    "reproduce",
    "run_filter",
    "run_kinematic",
    "run_ls",
    "run_nd",
    "sample_sensors",
    "smooth_wheel_speeds",
    "sample_times",
    "simulate",
    "summarize",
    "tire_forces",
    "true_measurements",
    "truth_of",
    "update",
]
