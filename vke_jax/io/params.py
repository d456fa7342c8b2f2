"""Parameter files: a tuned estimator's design model as `params.json`.

The file names the estimator by its registry name ("filter") and holds the numbers of its
design model that tuning changes: "Q", "R", and where the model has them "tire" and
"wheel_speed_noise". Loading starts from the registered estimator's own model and replaces
those leaves, so every other setting (the vehicle, the tire's zero-slip rule) is the
registered one.
"""

import dataclasses
import json

import equinox as eqx
import numpy as np

from .._checks import as_covariance, as_noise_density
from ..estimators import AbstractEstimator, estimator_names, get_estimator
from .tables import write_json

TIRE_KEYS = ("c1", "c2", "c3")


def _filter_names() -> list[str]:
    # The registered estimators with a design model: the ones a file can name.
    return [n for n in estimator_names() if get_estimator(n).model is not None]


def save_filter_params(path: str, estimator: str | AbstractEstimator, model) -> None:
    """Write a tuned design model's numbers as `params.json`.

    Keys: "filter" (the estimator's registry name), "Q", "R" (nested lists), and where the
    model has them "tire" ({"c1", "c2", "c3"}, [-]) and "wheel_speed_noise" (2x2 or null).
    `load_filter_params` reads it back; `vke reproduce --params` and
    `vke estimate --params` use it.

    Args:
        path: the file to write.
        estimator: a registered name ("ls", "nd", "nd_static", ...) or a registered
            estimator (the file names it, so loading needs it in the registry).
        model: its design model with the numbers to save (Q (n, n), R (m, m) in the
            model's units).

    Raises:
        ValueError: an unknown or unregistered estimator.
    """
    est = get_estimator(estimator)
    if est.name not in _filter_names():
        raise ValueError(
            f"the estimator {est.name!r} is not a registered filter estimator, so the file "
            f"could not be loaded; register it first (registered: {', '.join(_filter_names())})."
        )
    data = {"filter": est.name, "Q": np.asarray(model.Q), "R": np.asarray(model.R)}
    if hasattr(model, "tire"):
        data["tire"] = {k: float(getattr(model.tire, k)) for k in TIRE_KEYS}
    if hasattr(model, "wheel_speed_noise"):
        noise = model.wheel_speed_noise
        data["wheel_speed_noise"] = None if noise is None else np.asarray(noise)
    write_json(path, data)


def _read(path: str) -> dict:
    try:
        with open(path) as handle:
            data = json.load(handle)
    except FileNotFoundError:
        raise ValueError(f"parameter file {path!r} does not exist.") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"parameter file {path!r} is not valid JSON: {err}.") from None
    except (OSError, UnicodeDecodeError) as err:
        reason = "it is a directory" if isinstance(err, IsADirectoryError) else str(err)
        raise ValueError(f"cannot read parameter file {path!r}: {reason}; pass the params.json "
                         "that `vke tune` wrote.") from None  # fmt: skip
    if not isinstance(data, dict):
        raise ValueError(f"parameter file {path!r} must hold a JSON object.")
    return data


def _with_numbers(model, data: dict):
    """The registered `model` with the file's leaves (checked) in place of its own."""
    n, m = model.Q.shape[0], model.R.shape[0]
    Q = as_noise_density(data["Q"], n)
    # JSON gives nested lists; the checks take arrays.
    R = as_covariance(np.asarray(data["R"], float), m, "R")
    model = eqx.tree_at(lambda mo: (mo.Q, mo.R), model, (Q, R))
    if hasattr(model, "tire"):
        if not isinstance(data["tire"], dict):
            raise ValueError(f"'tire' must be an object {{{', '.join(TIRE_KEYS)}}}, got "
                             f"{data['tire']!r}.")  # fmt: skip
        unknown = [k for k in data["tire"] if k not in TIRE_KEYS]
        if unknown:
            raise ValueError(f"unknown 'tire' key(s) {unknown}; use {', '.join(TIRE_KEYS)}.")
        values = {k: float(v) for k, v in data["tire"].items()}
        model = eqx.tree_at(lambda mo: mo.tire, model, dataclasses.replace(model.tire, **values))
    if hasattr(model, "wheel_speed_noise") and "wheel_speed_noise" in data:
        noise = data["wheel_speed_noise"]
        if noise is not None:
            noise = as_covariance(np.asarray(noise, float), 2, "wheel_speed_noise",
                                  definite=False)  # fmt: skip
        # The registered model's noise may be None, which tree_at sees as no node at all.
        model = eqx.tree_at(lambda mo: mo.wheel_speed_noise, model, noise,
                            is_leaf=lambda x: x is None)  # fmt: skip
    return model


def load_filter_params(path: str):
    """Read `params.json` (see `save_filter_params`).

    The model is the registered estimator's design model with the file's "Q", "R" and,
    where the model has them, "tire" and "wheel_speed_noise" in place (a missing
    "wheel_speed_noise" keeps the registered one). Q may be a scalar (times I), an (n,)
    diagonal or (n, n); R and wheel_speed_noise a diagonal or a matrix; all are checked as
    covariances.

    Args:
        path: the file to read.

    Returns:
        (name, model): the estimator's registry name and its design model.

    Raises:
        ValueError: naming the file and the problem (missing, not JSON, an unknown
            "filter", a missing key, a value that is not a covariance or a tire).
    """
    data = _read(path)
    name = data.get("filter")
    names = _filter_names()
    if not isinstance(name, str) or name not in names:
        raise ValueError(
            f"parameter file {path!r}: 'filter' must name a registered filter estimator "
            f"({', '.join(repr(n) for n in names)}), got {name!r}."
        )
    model = get_estimator(name).model
    try:
        for key in ("Q", "R", *(("tire",) if hasattr(model, "tire") else ())):
            data[key]  # noqa: B018 (a missing key is named before any other problem)
        return name, _with_numbers(model, data)
    except KeyError as err:
        raise ValueError(f"parameter file {path!r} lacks the key {err}.") from None
    except (TypeError, ValueError, AttributeError) as err:
        raise ValueError(f"parameter file {path!r}: {err}") from None
