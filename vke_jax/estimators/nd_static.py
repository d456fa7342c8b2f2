"""The ND EKF with static load transfer (the thesis' Chapter V future work): 4 states."""

from ..filters.models.nd_static import NDStaticModel
from ._base import FilterEstimator, estimator_factory
from .nonlinear_deterministic import DEFAULT_ND_OPTIONS, DEFAULT_ND_Q_LAMBDA

DESCRIPTION = (
    "4-state ND EKF with static load transfer (normal loads from the pitch "
    "balance, no suspension states; the thesis' Chapter V future work), the robust "
    "ND start"
)


@estimator_factory
def nd_static_estimator() -> FilterEstimator:
    """The registered "nd_static" estimator (built on first use)."""
    return FilterEstimator(
        name="nd_static",
        label="ND EKF, static load transfer",
        color="tab:purple",
        model=NDStaticModel(q_lambda=DEFAULT_ND_Q_LAMBDA),
        options=DEFAULT_ND_OPTIONS,
        description=DESCRIPTION,
    )
