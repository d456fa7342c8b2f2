"""Smoothed estimators: a filter estimator followed by the RTS smoother (offline use).

A `SmoothedEstimator` wraps a `FilterEstimator`: it reads the same signals, starts from the
same prior and reports the same quantities, but its estimates at each sample use the whole
record (`filters.smoother.smooth`). The registry holds `nd_rts`, `ls_rts` and
`ls_tuned_rts`, the smoothed ND, LS and tuned LS filters, so `reproduce`, `monte_carlo` and
the plots compare them with the filters with no special case. Its `result` is the
smoothed `FilterResult` with the full smoothed covariance at every sample (what the NEES
needs); the innovation terms in it (NIS) are the filter's.
"""

import dataclasses

import equinox as eqx

from ..filters.ekf import AbstractDesignModel, FilterOptions, FilterResult
from ..filters.smoother import SmootherResult, smooth
from ._base import AbstractEstimator, EstimatorRun, FilterEstimator

_OWN_FIELDS = ("name", "label", "color", "description", "chunk_size", "filter")


class SmoothedEstimator(AbstractEstimator):
    """The fixed-interval smoother of a filter estimator (final).

    Attributes:
        name, label, color: registry key, legend text, matplotlib colour (static).
        filter: the `FilterEstimator` whose filter runs forward.
        chunk_size: None: one backward pass over the record; L: the checkpointed form
            (`smooth(..., chunk_size=L)`), for long records.
        description: one sentence for reports (static).

    `model`, `options` and the prior settings are the filter's; `replace(model=...)` (or
    `options=`, `lam0=`, ...) changes them in the wrapped filter.

    Example:
        >>> from vke_jax import get_estimator
        >>> rts = get_estimator("nd_rts")
        >>> rts.filter.name, rts.reported == get_estimator("nd").reported
        ('nd', True)
    """

    name: str = eqx.field(static=True)
    label: str = eqx.field(static=True)
    color: str = eqx.field(static=True)
    filter: FilterEstimator
    chunk_size: int | None = eqx.field(static=True, default=None)
    description: str = eqx.field(static=True, default="")

    def __check_init__(self):
        if not isinstance(self.filter, FilterEstimator):
            raise ValueError(
                "SmoothedEstimator needs a FilterEstimator to smooth, got "
                f"{type(self.filter).__name__}."
            )

    @property
    def model(self) -> AbstractDesignModel:
        return self.filter.model

    @property
    def options(self) -> FilterOptions:
        return self.filter.options

    @property
    def signal_names(self):
        return self.filter.signal_names

    @property
    def input_names(self):
        return self.filter.input_names

    @property
    def reported(self):
        return self.filter.reported

    @property
    def has_lambda(self):
        return self.filter.has_lambda

    @property
    def nees_states(self):
        return self.filter.nees_states

    @property
    def nis_dof(self):
        return self.filter.nis_dof

    def truth_states(self, traj):
        return self.filter.truth_states(traj)

    def select_signals(self, signals):
        """(us (T, p), zs (T, m)) of the design model from named signals."""
        return self.filter.select_signals(signals)

    def offset_prior(self, e, traj, *, continuous: bool = False):
        return self.filter.offset_prior(e, traj, continuous=continuous)

    def log_prior(self, first_row, **start):
        return self.filter.log_prior(first_row, **start)

    def smooth(self, ts, signals, x0, P0) -> SmootherResult:
        """The smoothed and filtered results on named signals from the prior (x0, P0).

        The smoothed result carries full covariances (T, n, n); the filtered one the
        filter's own options' (full only with `full_covariance`).
        """
        us, zs = self.select_signals(signals)
        full = dataclasses.replace(self.options, full_covariance=True)
        out = smooth(self.model, x0, P0, ts, us, zs, options=full, chunk_size=self.chunk_size)
        filtered = out.filtered
        if not self.options.full_covariance:
            filtered = dataclasses.replace(filtered, P=None)
        return SmootherResult(out.smoothed, filtered)

    def run(self, ts, signals, x0, P0, *, continuous=None):
        if continuous is not None:
            raise ValueError(
                f"the {self.name!r} smoother runs on the continuous-discrete filter; drop the "
                "continuous mode (or compare the filter alone there)."
            )
        return self.as_run(self.smooth(ts, signals, x0, P0).smoothed)

    def as_run(self, result: FilterResult) -> EstimatorRun:
        """The `EstimatorRun` of a (smoothed) filter result, as the filter maps it."""
        return self.filter.as_run(result)

    def at_interval(self, dt: float) -> "SmoothedEstimator":
        """The smoother of `filter.at_interval(dt)` (the same sub-steps both ways)."""
        inner = self.filter.at_interval(dt)
        return self if inner is self.filter else dataclasses.replace(self, filter=inner)

    def replace(self, **changes) -> "SmoothedEstimator":
        """A copy with fields changed: its own (`name`, `label`, `color`, `description`,
        `chunk_size`, `filter`) here, every other (`model`, `options`, `lam0`, ...) in the
        wrapped filter."""
        own = {k: v for k, v in changes.items() if k in _OWN_FIELDS}
        inner = {k: v for k, v in changes.items() if k not in _OWN_FIELDS}
        new = dataclasses.replace(self, **own)
        if inner:
            new = dataclasses.replace(new, filter=new.filter.replace(**inner))
        return new


def smoothed_estimator(
    filter: FilterEstimator, *, name: str | None = None, label: str | None = None,
    color: str | None = None, chunk_size: int | None = None,
) -> SmoothedEstimator:  # fmt: skip
    """The smoother of a filter estimator, named `<filter>_rts` unless told otherwise.

    Args:
        filter: the `FilterEstimator` to smooth. name, label, color: registry key, legend
            text, colour (default: `<name>_rts`, `<label> + RTS`, the filter's colour).
        chunk_size: see `SmoothedEstimator`.
    """
    return SmoothedEstimator(
        name=f"{filter.name}_rts" if name is None else name,
        label=f"{filter.label} + RTS" if label is None else label,
        color=filter.color if color is None else color,
        filter=filter,
        chunk_size=chunk_size,
        description=f"fixed-interval RTS smoother of the {filter.name} filter"
        + (f" ({filter.description})" if filter.description else ""),
    )


def nd_rts_estimator() -> SmoothedEstimator:
    """The registered "nd_rts": the smoothed default ND filter."""
    from .nonlinear_deterministic import nd_estimator

    return smoothed_estimator(nd_estimator(), color="tab:cyan")


def ls_rts_estimator() -> SmoothedEstimator:
    """The registered "ls_rts": the smoothed thesis LS filter."""
    from .linear_stochastic import ls_estimator

    return smoothed_estimator(ls_estimator(), color="tab:brown")


def ls_tuned_rts_estimator() -> SmoothedEstimator:
    """The registered "ls_tuned_rts": the smoothed `ls_tuned` preset (honest force std)."""
    from .linear_stochastic import ls_tuned_estimator

    return smoothed_estimator(ls_tuned_estimator(), color="tab:pink")
