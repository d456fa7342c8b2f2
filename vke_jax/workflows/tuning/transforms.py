"""Trainable leaves and their constraining transforms (unconstrained theta <-> leaf value)."""

from collections.abc import Callable, Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._types import Array

Transform = Literal["exp", "neg_exp", "softplus", "identity", "diag_exp", "cholesky"]


def _forward(transform: str, theta):
    if transform == "exp":
        return jnp.exp(theta)
    if transform == "neg_exp":  # a negative scalar (e.g. PKY1 in ISO-W), in relative steps
        return -jnp.exp(theta)
    if transform == "softplus":
        return jax.nn.softplus(theta)
    if transform == "identity":
        return theta
    if transform == "diag_exp":
        return jnp.diag(jnp.exp(theta))
    if transform == "cholesky":
        n = int(round((np.sqrt(8 * theta.shape[0] + 1) - 1) / 2))
        rows, cols = np.tril_indices(n)
        L = jnp.zeros((n, n), theta.dtype).at[rows, cols].set(theta)
        L = L.at[np.arange(n), np.arange(n)].set(jnp.exp(jnp.diagonal(L)))
        return L @ L.T
    raise ValueError(
        f"unknown transform {transform!r}; use exp, neg_exp, softplus, identity, diag_exp or "
        "cholesky."
    )


def _inverse(transform: str, value):
    value = jnp.asarray(value, float)
    if transform == "exp":
        return jnp.log(value)
    if transform == "neg_exp":
        return jnp.log(-value)
    if transform == "softplus":
        return value + jnp.log(-jnp.expm1(-value))
    if transform == "identity":
        return value
    if transform == "diag_exp":
        return jnp.log(jnp.diagonal(value))
    if transform == "cholesky":
        L = jnp.linalg.cholesky(value)
        L = L.at[np.arange(L.shape[0]), np.arange(L.shape[0])].set(jnp.log(jnp.diagonal(L)))
        return L[np.tril_indices(L.shape[0])]
    return _forward(transform, value)  # raises the unknown-transform error


class AttributePath:
    """A `where` for `Trainable` (and `eqx.tree_at`): the attributes `names` in turn.

    `AttributePath("tire", "c2")` reads `m.tire.c2`, as `lambda m: m.tire.c2` does, but two
    equal paths compare equal and its repr shows the path: fits with the same trainables
    share one compiled program, and a later process loads their traced program
    (`exported_programs`), which a lambda's identity would prevent.

    Example:
        >>> from vke_jax import BurckhardtParams
        >>> AttributePath("c2")(BurckhardtParams())
        26.0
        >>> AttributePath("tire", "c2") == AttributePath("tire", "c2")
        True
    """

    __slots__ = ("names",)

    def __init__(self, *names: str):
        if not names or not all(isinstance(n, str) and n.isidentifier() for n in names):
            raise ValueError(f"an attribute path needs attribute names, got {names!r}.")
        object.__setattr__(self, "names", names)

    def __setattr__(self, name, value):
        raise AttributeError("AttributePath is immutable.")

    def __call__(self, tree):
        for name in self.names:
            tree = getattr(tree, name)
        return tree

    def __eq__(self, other):
        return isinstance(other, AttributePath) and other.names == self.names

    def __hash__(self):
        return hash((AttributePath, self.names))

    def __repr__(self):
        return f"AttributePath{self.names!r}"


class Trainable(eqx.Module):
    """One trainable leaf: a name for reports, where it sits, how it is constrained.

    Attributes:
        name: label in the history and reports (e.g. "c2", "Q_diag").
        where: function from the parameters to the leaf, as for `eqx.tree_at`; an
            `AttributePath` lets fits with equal trainables share their programs.
        transform: "exp" or "softplus" (positive scalar/array), "neg_exp" (negative),
            "identity", "diag_exp" (a diagonal covariance from its log-diagonal) or
            "cholesky" (a full covariance from a Cholesky factor with log-diagonal).
        index: train only this entry of the leaf array (e.g. (7, 7) for the lambda noise
            in the ND model's Q); None trains the whole leaf.

    Example:
        >>> Trainable("c2", lambda m: m.tire.c2, "exp")  # doctest: +SKIP
    """

    name: str = eqx.field(static=True)
    where: Callable = eqx.field(static=True)
    transform: str = eqx.field(static=True, default="exp")
    index: tuple[int, ...] | None = eqx.field(static=True, default=None)

    def get(self, params):
        """The constrained value this trainable controls (the leaf, or its `index` entry)."""
        value = self.where(params)
        return value if self.index is None else jnp.asarray(value)[self.index]

    def set(self, params, value):
        """`params` with this trainable's value replaced by `value` (same shape as `get`)."""
        if self.index is not None:
            value = jnp.asarray(self.where(params)).at[self.index].set(value)
        return eqx.tree_at(self.where, params, value)


def initial_unconstrained(params, trainables: Sequence[Trainable]) -> dict[str, Array]:
    """The unconstrained starting values of the trainable leaves of `params`.

    Args:
        params: the parameters (e.g. a design model).
        trainables: the leaves to read.

    Returns:
        {name: unconstrained array} (shape per transform: the leaf's for exp, softplus and
        identity, (n,) for diag_exp, (n (n + 1) / 2,) for cholesky).

    Raises:
        ValueError: a trainable leaf does not exist in `params`, or its value is outside the
            transform's range (e.g. a non-positive value under "exp").
    """
    theta = {}
    for t in trainables:
        try:
            value = t.get(params)
        except (AttributeError, IndexError, KeyError, TypeError) as err:
            raise ValueError(
                f"trainable {t.name!r} does not exist in the parameters: {err}."
            ) from None
        value = jnp.asarray(value, float)
        u = _inverse(t.transform, value)
        if not bool(jnp.all(jnp.isfinite(u))):
            raise ValueError(
                f"trainable {t.name!r} has a starting value {np.asarray(value).tolist()} "
                f"outside the range of its transform {t.transform!r}."
            )
        theta[t.name] = u
    return theta


def apply_unconstrained(params, trainables: Sequence[Trainable], theta: dict[str, Array]):
    """`params` with each trainable leaf replaced by transform(theta[name]).

    Args:
        params: the parameters. trainables: the leaves to set.
        theta: {name: unconstrained array} (as from `initial_unconstrained`).
    """
    for t in trainables:
        params = t.set(params, _forward(t.transform, theta[t.name]))
    return params


def float_leaves_as_arrays(tree):
    """`tree` with its Python-float leaves as float64 arrays.

    `eqx.tree_at(..., 0.8)` leaves a Python float, which traces as a weak type: two models
    that differ only in that would compile separate programs.
    """
    return jax.tree.map(lambda a: jnp.asarray(a, float) if isinstance(a, float) else a, tree)
