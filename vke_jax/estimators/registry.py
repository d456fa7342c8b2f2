"""The estimator registry: the names the CLI, the parameter files and the results use.

`get_estimator(name)` gives the registered estimator, `register_estimator(est)` adds one
(under `est.name`), `estimator_names()` lists them in registration order. The package
registers the thesis' four (`kinematic`, `ls`, `nd`, `nd_thesis`), `nd_inputs` (the ND
filter with wheel-speed inputs, the default before the wheel speeds became states),
`nd_static`, the ND filter with static load transfer, `ls_tuned`, the LS filter with
honest force covariances, and `nd_rts`, `ls_rts`, `ls_tuned_rts`, the RTS smoothers of the
ND, LS and tuned LS filters (`estimators.smoothed`, for records analysed offline).

Example:
    >>> from vke_jax import estimator_names, get_estimator
    >>> estimator_names()[:4]
    ('kinematic', 'ls', 'nd', 'nd_thesis')
    >>> get_estimator("nd").label
    'ND EKF'
"""

from collections.abc import Callable

import jax

from ._base import AbstractEstimator
from .kinematic import KINEMATIC
from .linear_stochastic import ls_estimator, ls_tuned_estimator
from .nd_static import nd_static_estimator
from .nd_thesis import nd_thesis_estimator
from .nonlinear_deterministic import nd_estimator, nd_inputs_estimator
from .smoothed import ls_rts_estimator, ls_tuned_rts_estimator, nd_rts_estimator

# name -> estimator, or a factory of the package's own estimators, called on first use
# (building their models at import would start JAX's backend).
_REGISTRY: dict[str, AbstractEstimator | Callable[[], AbstractEstimator]] = {}


def register_estimator(estimator: AbstractEstimator, *, replace: bool = False) -> AbstractEstimator:
    """Register `estimator` under its `name`; returns it.

    Args:
        estimator: any `AbstractEstimator`.
        replace: allow replacing an estimator registered under the same name.

    Raises:
        ValueError: not an estimator, an empty or comma-containing name, or a name already
            registered (without `replace`).
    """
    if not isinstance(estimator, AbstractEstimator):
        raise ValueError(
            f"register_estimator needs an AbstractEstimator, got {type(estimator).__name__}."
        )
    name = estimator.name
    if not (isinstance(name, str) and name.strip() and "," not in name and name == name.strip()):
        raise ValueError(
            f"an estimator name must be a non-empty word without commas, got {name!r}."
        )
    if name in _REGISTRY and not replace and _resolve(name) is not estimator:
        raise ValueError(
            f"an estimator named {name!r} is registered already; give yours another name "
            "(estimator.replace(name=...)) or pass replace=True."
        )
    _REGISTRY[name] = estimator
    return estimator


def get_estimator(name: str | AbstractEstimator) -> AbstractEstimator:
    """The registered estimator called `name` (an estimator object is returned as it is).

    Raises:
        ValueError: naming the unknown estimator and the registered ones.
    """
    if isinstance(name, AbstractEstimator):
        return name
    try:
        return _resolve(name)
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown estimator(s) [{name!r}]; choose from {list(_REGISTRY)} (or register "
            "yours with register_estimator)."
        ) from None


def _resolve(name: str) -> AbstractEstimator:
    entry = _REGISTRY[name]
    if not isinstance(entry, AbstractEstimator):
        # Built eagerly even on a first use inside a trace (no tracer kept in the registry).
        with jax.ensure_compile_time_eval():
            entry = _REGISTRY[name] = entry()
    return entry


def get_estimators(names) -> tuple[AbstractEstimator, ...]:
    """`get_estimator` of each entry of a sequence (names or estimators).

    Raises:
        ValueError: an empty sequence, an unknown name, or a name given twice.
    """
    if isinstance(names, str | AbstractEstimator):
        names = (names,)
    unknown = [n for n in names if not isinstance(n, AbstractEstimator) and n not in _REGISTRY]
    if unknown:
        raise ValueError(f"unknown estimator(s) {unknown}; choose from {list(_REGISTRY)}.")
    estimators = tuple(get_estimator(n) for n in names)
    if not estimators:
        raise ValueError(f"give at least one estimator from {list(_REGISTRY)}.")
    seen = [e.name for e in estimators]
    if len(set(seen)) != len(seen):
        raise ValueError(f"estimators must not repeat, got {seen}.")
    return estimators


def estimator_names() -> tuple[str, ...]:
    """The registered names, in registration order."""
    return tuple(_REGISTRY)


_REGISTRY.update(
    kinematic=KINEMATIC,
    ls=ls_estimator,
    nd=nd_estimator,
    nd_thesis=nd_thesis_estimator,
    nd_inputs=nd_inputs_estimator,
    nd_static=nd_static_estimator,
    ls_tuned=ls_tuned_estimator,
    nd_rts=nd_rts_estimator,
    ls_rts=ls_rts_estimator,
    ls_tuned_rts=ls_tuned_rts_estimator,
)
