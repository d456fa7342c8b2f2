"""vke_jax: vehicle state and tire-force estimation as differentiable simulation in JAX.

Importing vke_jax ENABLES FLOAT64 in JAX (`jax_enable_x64 = True`): the filters' covariances
span 1e-5 to 1e6 and need it. This is the only thing that happens on import (JAX's backend is
not started: the registered estimators are built on first use).

The public API is re-exported here: the physics (`simulate`, parameters, manoeuvres,
sensors), the filter core (`run_filter`, `step`, design models), the estimators and their
registry (`get_estimator`, `register_estimator`, `estimator_names`), and the workflows
(`monte_carlo`, `reproduce`, `fit`, `make_loss`, `estimate`, `estimate_csv`). Where things
are: docs/architecture.md.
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
    get_estimators,
    input_nd_model,
    register_estimator,
    run_kinematic,
    run_ls,
    run_nd,
    truth_of,
)
from .estimators.smoothed import SmoothedEstimator, smoothed_estimator  # noqa: E402
from .filters.ekf import (  # noqa: E402
    AbstractDesignModel,
    FilterOptions,
    FilterResult,
    FilterState,
    NeesReference,
    init_state,
    predict,
    run_filter,
    run_steps,
    select_signals,
    step,
    update,
)
from .filters.models.kinematic import kinematic_estimate  # noqa: E402
from .filters.models.linear_stochastic import LinearStochasticModel, ls_initial_state  # noqa: E402
from .filters.models.nd_static import NDStaticModel  # noqa: E402
from .filters.models.nd_wheel_states import NDWheelStateModel  # noqa: E402
from .filters.models.nonlinear_deterministic import (  # noqa: E402
    NonlinearDeterministicModel,
    nd_initial_state,
)
from .filters.smoother import SmootherResult, smooth  # noqa: E402
from .vehicle.magic_formula import MagicFormulaParams, magic_formula_forces  # noqa: E402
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
from .workflows.logs import LogEstimate, LogRun, estimate, estimate_csv  # noqa: E402
from .workflows.montecarlo import Dispersion, MonteCarloResult, monte_carlo  # noqa: E402
from .workflows.reproduction import (  # noqa: E402
    Reproduction,
    consistency_summary,
    reproduce,
    summarize,
)
from .workflows.tuning import (  # noqa: E402
    AttributePath,
    FitResult,
    Trainable,
    TuningBatch,
    fit,
    fit_in_background,
    make_loss,
    preset_trainables,
)

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_ND_OPTIONS",
    "DEFAULT_R0",
    "ESTIMATE_NAMES",
    "FORCE_NAMES",
    "MANEUVERS",
    "MIN_SPEED",
    "ROAD_SURFACES",
    "SENSOR_NAMES",
    "STATE_NAMES",
    "WINDOW",
    "AbstractDesignModel",
    "AbstractEstimator",
    "AbstractManeuver",
    "AttributePath",
    "BurckhardtParams",
    "Dispersion",
    "EstimatorRun",
    "FilterEstimator",
    "FilterOptions",
    "FilterResult",
    "FilterState",
    "FitResult",
    "FrictionRamp",
    "FrictionStep",
    "KinematicEstimator",
    "NeesReference",
    "SmoothedEstimator",
    "SmootherResult",
    "MagicFormulaParams",
    "LinearStochasticModel",
    "LogEstimate",
    "LogRun",
    "MonteCarloResult",
    "NDStaticModel",
    "NDWheelStateModel",
    "NonlinearDeterministicModel",
    "PlantOutputs",
    "Reproduction",
    "SineWithDwell",
    "SolverStats",
    "StepSteer",
    "TabulatedManeuver",
    "ThesisManeuver",
    "Trainable",
    "Trajectory",
    "TuningBatch",
    "VehicleParams",
    "axle_slip",
    "burckhardt_mu",
    "burckhardt_mu_over_s",
    "consistency_summary",
    "default_nd_model",
    "input_nd_model",
    "enable_compilation_cache",
    "estimate",
    "estimate_csv",
    "estimator_names",
    "fit",
    "fit_in_background",
    "get_estimator",
    "get_estimators",
    "smooth",
    "smoothed_estimator",
    "magic_formula_forces",
    "init_state",
    "initial_state",
    "kinematic_estimate",
    "ls_initial_state",
    "make_loss",
    "monte_carlo",
    "nd_initial_state",
    "plant_dynamics",
    "predict",
    "preset_trainables",
    "register_estimator",
    "reproduce",
    "run_filter",
    "run_kinematic",
    "run_ls",
    "run_nd",
    "run_steps",
    "sample_sensors",
    "sample_times",
    "select_signals",
    "simulate",
    "smooth_wheel_speeds",
    "step",
    "summarize",
    "tire_forces",
    "true_measurements",
    "truth_of",
    "update",
]
