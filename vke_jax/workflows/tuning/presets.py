"""The presets behind `vke tune`: trainables by target, starting models, NLL settings.

Every choice is made by what the estimator's design model has (a `tire`, a state named
"lam", wheel speeds as inputs), never by the estimator's name.
"""

from collections.abc import Mapping, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ...estimators import AbstractEstimator
from ...vehicle.magic_formula import MagicFormulaParams, coefficient_names
from ...vehicle.params import BurckhardtParams
from .losses import (
    ROBUST_ND_NLL,
    smoothing_width,
    tunable_estimator,
    wheel_speed_smoothing_problem,
)
from .transforms import AttributePath, Trainable

TUNE_TARGETS = ("q", "r", "burckhardt", "lambda-noise", "tire")
# The Magic Formula coefficients "tire" tunes by default: the ones the NLL of the thesis'
# manoeuvre recovers (docs/model.md, "Magic Formula tyres", measured): the cornering
# stiffness PKY1 (NLL minimum +3.5% off at 1 kHz) and the longitudinal peak PDX1 against the
# frozen lateral one (-3.7%). PKX1's minimum is 15-19% low (a design-model bias), and the
# common scale of PDX1 and PDY1 is lambda's.
DEFAULT_TIRE_KEYS = ("PDX1", "PKY1")
# The keys of `vke tune --init` (see `initial_model`); besides these, "q_<state>" and
# "r_<measurement>" name one diagonal entry of Q or R (`entry_keys`).
INIT_KEYS = ("c1", "c2", "c3", "q_lambda", "q", "r")


def is_entry_key(key: str) -> bool:
    """Whether `key` has the form of a Q or R diagonal entry's key ("q_vx", "r_ax")."""
    return key.startswith(("q_", "r_")) and len(key) > 2 and key != "q_lambda"


def entry_keys(model) -> dict[str, tuple[str, int]]:
    """The keys of the diagonal entries of a design model's Q and R.

    Args:
        model: a design model with `state_names` (Q is n x n) and `measurement_names` (R).

    Returns:
        {"q_<state>": ("Q", i), "r_<measurement>": ("R", j)} in the models' order.

    Example:
        >>> from vke_jax.estimators import default_nd_model
        >>> keys = entry_keys(default_nd_model())
        >>> keys["q_vx"], keys["q_tau_r"], keys["r_ax"]
        (('Q', 0), ('Q', 11), ('R', 3))
    """
    out = {f"q_{n}": ("Q", i) for i, n in enumerate(model.state_names)}
    out.update({f"r_{n}": ("R", j) for j, n in enumerate(model.measurement_names)})
    return out


def _entry(model, key: str, flag: str, est_name: str) -> tuple[str, int]:
    keys = entry_keys(model)
    if key not in keys:
        wanted = "q_<state>" if key.startswith("q_") else "r_<measurement>"
        raise ValueError(f"{flag} {key}: {est_name}'s design model has no such entry; a "
                         f"{wanted} key is one of "
                         f"{', '.join(k for k in keys if k[0] == key[0])}.")  # fmt: skip
    return keys[key]


def held_entries(
    estimator: str | AbstractEstimator, targets: Sequence[str], keys: Sequence[str]
) -> dict[str, np.ndarray]:
    """The masks that hold diagonal entries of Q or R at their start (`vke tune --hold`).

    Args:
        estimator: a registered name or an estimator with a design model.
        targets: the tuning targets: a "q_<state>" key needs "q", an "r_<measurement>" "r".
        keys: entry keys (`entry_keys`), e.g. ("q_tau_f", "q_tau_r").

    Returns:
        {"Q": bool (n,), "R": bool (m,)} (True: held), for the matrices with a held entry;
        the `held` argument of `fit` for the "q" and "r" trainables.

    Raises:
        ValueError: an unknown key, one whose target is not tuned, or every entry held.

    Example:
        >>> masks = held_entries("nd", ("q",), ("q_tau_f", "q_tau_r"))
        >>> masks["Q"].nonzero()[0].tolist()
        [10, 11]
    """
    est = tunable_estimator(estimator)
    model = est.model
    masks: dict[str, np.ndarray] = {}
    for key in keys:
        if not is_entry_key(key):
            raise ValueError(f"--hold {key}: name a diagonal entry as q_<state> or "
                             "r_<measurement>, e.g. q_tau_f.")  # fmt: skip
        matrix, i = _entry(model, key, "--hold", est.name)
        if matrix.lower() not in targets:
            raise ValueError(f"--hold {key} holds an entry of {matrix}, which is not tuned: "
                             f"add {matrix.lower()} to --tune.")  # fmt: skip
        n = getattr(model, matrix).shape[0]
        masks.setdefault(matrix, np.zeros(n, bool))[i] = True
    for matrix, mask in masks.items():
        if mask.all():
            raise ValueError(f"--hold holds every diagonal entry of {matrix}: drop "
                             f"{matrix.lower()} from --tune instead.")  # fmt: skip
    return masks


def has_tire(model) -> bool:
    """Whether a design model carries a tire curve (`model.tire`, e.g. Burckhardt's)."""
    return model is not None and hasattr(model, "tire")


def lambda_index(model) -> int | None:
    """The index of the state named "lam" (the friction scale) in the model, or None."""
    names = () if model is None else tuple(model.state_names)
    return names.index("lam") if "lam" in names else None


def preset_trainables(
    estimator: str | AbstractEstimator,
    targets: Sequence[str],
    *,
    tire_keys: Sequence[str] = DEFAULT_TIRE_KEYS,
) -> list[Trainable]:
    """The trainables behind `vke tune --tune ...` for the estimator's design model.

    - "q": the diagonal of Q (log-parametrised); "r": the diagonal of R.
    - "burckhardt" (a model with a `tire`, e.g. ND): c2 and c3 of the filter's tire model.
      c1 is frozen: c1 and the estimated lambda only appear as their product (which sets
      the friction peak), so the identifiable quantities are the shape, c2 and c3/c1, which
      the report gives. `vke tune` first rescales the start to c1 = 1
      (`BurckhardtParams.with_unit_c1`): the filter's lambda prior, bounds and random walk
      are set for lambda ~ 1 on the nominal road, and the true shape with c1 = 0.8 gives a
      66% larger vx error than with c1 = 1 (the trade-off is exact in the force model, not
      in the filter). Tune it with the robust NLL (`ROBUST_ND_NLL`): the plain Gaussian NLL
      of the ND filter is lowest at a stiffer, flatter curve (c2 ~ 38), pulled by the
      wheel-speed noise in the inputs and by the samples right after the friction drop.
    - "lambda-noise" (a model with a state "lam", e.g. ND): the random-walk intensity
      Q[i, i] of lambda (i = 7 in the ND model).
    - "tire" (a model whose `tire` is one `MagicFormulaParams`): the coefficients
      `tire_keys` (default `DEFAULT_TIRE_KEYS`), the others frozen; a positive one
      log-parametrised ("exp"), a negative one as -exp ("neg_exp"), a zero one as it is.
      The common scale of the peaks PDX1, PDY1 trades off with lambda as c1 does: tune one
      of them, not both.

    Args:
        estimator: a registered name or an estimator with a design model.
        targets: entries of `TUNE_TARGETS`.
        tire_keys: the Magic Formula coefficients of "tire".

    Raises:
        ValueError: an unknown target, or one the estimator's model does not have.
    """
    est = tunable_estimator(estimator)
    out = []
    for target in targets:
        if target not in TUNE_TARGETS:
            raise ValueError(f"unknown tuning target {target!r}; choose from {TUNE_TARGETS}.")
        if target == "q":
            out.append(Trainable("Q", AttributePath("Q"), "diag_exp"))
        elif target == "r":
            out.append(Trainable("R", AttributePath("R"), "diag_exp"))
        elif target == "burckhardt":
            if not has_tire(est.model) or not isinstance(est.model.tire, BurckhardtParams):
                raise ValueError(f"--tune {target} needs the ND filter (--filter nd) or "
                                 f"another with a tire model; {est.name} has none.")  # fmt: skip
            out.append(Trainable("c2", AttributePath("tire", "c2"), "exp"))
            out.append(Trainable("c3", AttributePath("tire", "c3"), "exp"))
        elif target == "tire":
            out.extend(_tire_trainables(est, tire_keys))
        else:
            i = lambda_index(est.model)
            if i is None:
                raise ValueError(f"--tune {target} needs the ND filter (--filter nd) or "
                                 f"another with a state lam; {est.name} has none.")  # fmt: skip
            out.append(Trainable("q_lambda", AttributePath("Q"), "exp", index=(i, i)))
    return out


def _tire_trainables(est, keys: Sequence[str]) -> list[Trainable]:
    tire = getattr(est.model, "tire", None) if est.model is not None else None
    if not isinstance(tire, MagicFormulaParams):
        raise ValueError(f"--tune tire needs a filter whose design model has a Magic Formula "
                         f"tyre (e.g. --filter nd --tire FILE.tir); {est.name}'s has "
                         f"{type(tire).__name__ if tire is not None else 'none'}; for "
                         "Burckhardt's curve use --tune burckhardt.")  # fmt: skip
    known = coefficient_names()
    unknown = [k for k in keys if k not in known]
    if unknown or not keys:
        raise ValueError(f"unknown Magic Formula coefficients {unknown}; choose from the "
                         f".tir keys {', '.join(known)}.")  # fmt: skip
    out = []
    for key in keys:
        # Signed log-parametrisation: Adam's steps are relative, whatever the coefficient's
        # scale (PKX1 ~ 20, PDX1 ~ 1); a coefficient at 0 is tuned as it is.
        value = float(np.asarray(getattr(tire, key)))
        transform = "exp" if value > 0 else "neg_exp" if value < 0 else "identity"
        out.append(Trainable(key, AttributePath("tire", key), transform))
    return out


def scale_tire_to_unit_c1(model):
    """The design model with its tire curve scaled to c1 = 1 (`with_unit_c1`).

    The start of a Burckhardt fit: c1 and lambda trade off, so the scale is fixed at c1 = 1
    and the filter's lambda carries the friction level.
    """
    return eqx.tree_at(lambda m: m.tire, model, model.tire.with_unit_c1())


def initial_model(
    estimator: str | AbstractEstimator, targets: Sequence[str], init: Mapping[str, float]
):
    """The design model tuning starts from: the estimator's, then the `--init` values.

    Args:
        estimator: a registered name or an estimator with a design model.
        targets: the tuning targets (with "q", a zero diagonal entry of Q is raised to 1e-8:
            the log-parametrised diagonal needs positive starting values).
        init: {key: value} with keys from `INIT_KEYS`: c1, c2, c3 (the tire's Burckhardt
            coefficients [-]), q_lambda (lambda's random-walk intensity [1/s]), q and r
            (Q = q I, R = r I in the model's units); or, for a model with a Magic Formula
            tyre, any `.tir` coefficient (e.g. PKX1=17.3): the filter's start, while the
            simulated plant keeps the tyre it was given (a recovery run); "q_<state>" and
            "r_<measurement>" (`entry_keys`) set one diagonal entry, after q and r.

    Raises:
        ValueError: an unknown key, or one the estimator's model does not have.
    """
    est = tunable_estimator(estimator)
    model = est.model
    mf_keys = [k for k in init if k in coefficient_names()]
    unknown = [k for k in init if k not in INIT_KEYS and k not in mf_keys and not is_entry_key(k)]
    if unknown:
        raise ValueError(f"unknown --init keys {unknown}; use {', '.join(INIT_KEYS)}, "
                         "q_<state>, r_<measurement> or, with a Magic Formula tyre (--tire), "
                         "its .tir coefficients.")  # fmt: skip
    if mf_keys:
        if not isinstance(getattr(model, "tire", None), MagicFormulaParams):
            raise ValueError(f"--init {mf_keys[0]} is a Magic Formula coefficient: it needs "
                             "a filter with a Magic Formula tyre (--filter nd --tire "
                             "FILE.tir).")  # fmt: skip
        model = eqx.tree_at(lambda m: tuple(getattr(m.tire, k) for k in mf_keys), model,
                            tuple(float(init[k]) for k in mf_keys))  # fmt: skip
    for key in ("c1", "c2", "c3"):
        if key in init:
            if not has_tire(model):
                raise ValueError(f"--init {key} applies to a filter with a tire model (the ND "
                                 f"filter) only; {est.name} has none.")  # fmt: skip
            model = eqx.tree_at(lambda m, k=key: getattr(m.tire, k), model, init[key])
    if "q" in init:
        model = eqx.tree_at(lambda m: m.Q, model, init["q"] * jnp.eye(model.Q.shape[0]))
    if "r" in init:
        model = eqx.tree_at(lambda m: m.R, model, init["r"] * jnp.eye(model.R.shape[0]))
    for key in (k for k in init if is_entry_key(k)):
        matrix, i = _entry(model, key, "--init", est.name)
        value = getattr(model, matrix).at[i, i].set(init[key])
        model = eqx.tree_at(lambda m, a=matrix: getattr(m, a), model, value)
    if "q_lambda" in init:
        i = lambda_index(model)
        if i is None:
            raise ValueError("--init q_lambda applies to a filter with a state lam (the ND "
                             f"filter) only; {est.name} has none.")  # fmt: skip
        model = eqx.tree_at(lambda m: m.Q, model, model.Q.at[i, i].set(init["q_lambda"]))
    diagonal = jnp.diagonal(model.Q)
    if "q" in targets and not bool(jnp.all(diagonal > 0)):
        # A log-parametrised diagonal needs positive starting values (the ND model's Q is
        # 0 but for lambda).
        Q = model.Q + jnp.diag(jnp.where(diagonal > 0, 0.0, 1e-8))
        model = eqx.tree_at(lambda m: m.Q, model, Q)
    return model


def nll_settings(
    estimator: str | AbstractEstimator, loss: str, dof: float | None,
    smoothing_s: float | None, rate: float,
) -> dict:  # fmt: skip
    """The NLL options of `vke tune` after defaults.

    A filter whose wheel speeds are inputs (nd_inputs, nd_static) gets `ROBUST_ND_NLL` by
    default; any other the Gaussian likelihood on raw data.

    Args:
        estimator: a registered name or an estimator with a design model.
        loss: the loss kind; the settings apply to "nll" only.
        dof: Student-t degrees of freedom, inf for Gaussian, None for the default.
        smoothing_s: wheel-speed averaging window [s] (0: raw), None for the default.
        rate: sensor rate [Hz].

    Returns:
        {"dof", "wheel_speed_smoothing_s", "wheel_speed_smoothing"} (the last in samples);
        Gaussian and raw unless the loss is "nll".

    Raises:
        ValueError: a setting given for another loss, or averaging for a filter that
            measures its wheel speeds.
    """
    est = tunable_estimator(estimator)
    if loss != "nll":
        if dof is not None or smoothing_s is not None:
            raise ValueError("--nll-dof and --smooth-wheel-speeds apply to --loss nll only.")
        return {"dof": None, "wheel_speed_smoothing_s": 0.0, "wheel_speed_smoothing": 1}
    problem = wheel_speed_smoothing_problem(est)
    if problem is not None:
        if smoothing_s:
            raise ValueError(f"--smooth-wheel-speeds {problem}")
        smoothing_s = 0.0
    robust = ROBUST_ND_NLL if problem is None else {"dof": None}
    dof = robust["dof"] if dof is None else (None if np.isinf(dof) else dof)
    if smoothing_s is None:
        smoothing_s = robust["wheel_speed_smoothing_s"]
    width = smoothing_width(smoothing_s, rate)
    return {"dof": dof, "wheel_speed_smoothing_s": smoothing_s, "wheel_speed_smoothing": width}
