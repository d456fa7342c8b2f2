"""Estimators: one interface (`AbstractEstimator`), one file per estimator, a registry."""

from ._base import (
    LOG_PRIOR_VAR,
    AbstractEstimator,
    EstimatorRun,
    FilterEstimator,
    plant_truth,
    record_signals,
    truth_of,
)
from .kinematic import KinematicEstimator, run_kinematic
from .linear_stochastic import run_ls
from .nonlinear_deterministic import (
    CONTINUOUS_ND_SUSPENSION_P0,
    DEFAULT_ND_COASTING_SENSITIVITY,
    DEFAULT_ND_JUMP_THRESHOLD,
    DEFAULT_ND_LAMBDA_GATE,
    DEFAULT_ND_OPTIONS,
    DEFAULT_ND_Q,
    DEFAULT_ND_Q_LAMBDA,
    DEFAULT_ND_Q_LAMBDA_COASTING,
    DEFAULT_ND_SUSPENSION_P0,
    DEFAULT_ND_TORQUE_JUMP_THRESHOLD,
    THESIS_ND_OPTIONS,
    default_nd_model,
    input_nd_model,
    run_nd,
    thesis_nd_model,
)
from .registry import estimator_names, get_estimator, get_estimators, register_estimator

__all__ = [
    "CONTINUOUS_ND_SUSPENSION_P0",
    "DEFAULT_ND_COASTING_SENSITIVITY",
    "DEFAULT_ND_JUMP_THRESHOLD",
    "DEFAULT_ND_TORQUE_JUMP_THRESHOLD",
    "DEFAULT_ND_LAMBDA_GATE",
    "DEFAULT_ND_Q_LAMBDA_COASTING",
    "DEFAULT_ND_OPTIONS",
    "DEFAULT_ND_Q",
    "DEFAULT_ND_Q_LAMBDA",
    "DEFAULT_ND_SUSPENSION_P0",
    "LOG_PRIOR_VAR",
    "THESIS_ND_OPTIONS",
    "AbstractEstimator",
    "EstimatorRun",
    "FilterEstimator",
    "KinematicEstimator",
    "default_nd_model",
    "estimator_names",
    "get_estimator",
    "get_estimators",
    "input_nd_model",
    "plant_truth",
    "record_signals",
    "register_estimator",
    "run_kinematic",
    "run_ls",
    "run_nd",
    "thesis_nd_model",
    "truth_of",
]
