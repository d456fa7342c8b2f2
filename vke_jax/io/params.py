"""Parameter files: a tuned estimator's design model as `params.json`."""

import json

import numpy as np

from .tables import write_json


def save_filter_params(path: str, filter_kind: str, model) -> None:
    """Write a tuned LS or ND design model's numbers as `params.json`.

    Keys: "filter" ("ls" | "nd"), "Q", "R" (nested lists), and for ND "tire"
    ({"c1", "c2", "c3"}) and "wheel_speed_noise" (2x2 or null). `load_filter_params` reads
    it back; `vke reproduce --params` and `vke estimate --params` use it.
    """
    data = {"filter": filter_kind, "Q": np.asarray(model.Q), "R": np.asarray(model.R)}
    if filter_kind == "nd":
        data["tire"] = {k: float(getattr(model.tire, k)) for k in ("c1", "c2", "c3")}
        noise = model.wheel_speed_noise
        data["wheel_speed_noise"] = None if noise is None else np.asarray(noise)
    write_json(path, data)


def load_filter_params(path: str):
    """Read `params.json` (see `save_filter_params`); returns (filter_kind, design model).

    Raises:
        ValueError: naming the file and the problem (missing, not JSON, wrong keys).
    """
    from ..filters.models.linear_stochastic import LinearStochasticModel
    from ..filters.models.nonlinear_deterministic import NonlinearDeterministicModel
    from ..vehicle.params import BurckhardtParams

    try:
        with open(path) as handle:
            data = json.load(handle)
    except FileNotFoundError:
        raise ValueError(f"parameter file {path!r} does not exist.") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"parameter file {path!r} is not valid JSON: {err}.") from None
    kind = data.get("filter")
    try:
        if kind == "ls":
            return kind, LinearStochasticModel(Q=np.asarray(data["Q"]), R=np.asarray(data["R"]))
        if kind == "nd":
            noise = data.get("wheel_speed_noise")
            tire = BurckhardtParams(**{k: float(v) for k, v in data["tire"].items()})
            return kind, NonlinearDeterministicModel(
                tire=tire, Q=np.asarray(data["Q"]), R=np.asarray(data["R"]),
                wheel_speed_noise=None if noise is None else np.asarray(noise),
            )  # fmt: skip
    except KeyError as err:
        raise ValueError(f"parameter file {path!r} lacks the key {err}.") from None
    raise ValueError(f"parameter file {path!r}: 'filter' must be 'ls' or 'nd', got {kind!r}.")
