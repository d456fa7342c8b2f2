"""The ND EKF exactly as the thesis' equations read: one plain update per sample, Q = 0,
exact wheel-speed inputs, no state bounds (it diverges in most runs from P0 = 1e6)."""

from ._base import FilterEstimator, estimator_factory
from .nonlinear_deterministic import THESIS_ND_OPTIONS, thesis_nd_model

DESCRIPTION = (
    "the ND EKF with one plain update per sample, Q = 0 and no bounds, as the "
    "thesis' equations read"
)


@estimator_factory
def nd_thesis_estimator() -> FilterEstimator:
    """The registered "nd_thesis" estimator (built on first use)."""
    return FilterEstimator(
        name="nd_thesis",
        label="ND EKF (thesis: plain, Q=0)",
        color="tab:gray",
        model=thesis_nd_model(),
        options=THESIS_ND_OPTIONS,
        thesis_filter="nd",
        description=DESCRIPTION,
    )
