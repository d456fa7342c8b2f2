"""File I/O on top of the core: CSV tables and JSON summaries."""

import csv
import json
import math
import os
from collections.abc import Sequence

import numpy as np


def ensure_writable_dir(path: str) -> str:
    """Create directory `path` if needed and check that it can be written; return it.

    Raises:
        ValueError: naming the directory when it cannot be created or written.
    """
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create output directory {path!r}: {err.strerror}.") from err
    if not os.access(path, os.W_OK):
        raise ValueError(f"output directory {path!r} is not writable.")
    return path


def ensure_writable_file(path: str) -> str:
    """Check that file `path` can be created (its directory exists or is made); return it."""
    parent = os.path.dirname(os.path.abspath(path))
    ensure_writable_dir(parent)
    return path


def write_csv(path: str, columns: Sequence[str], data: np.ndarray) -> None:
    """Write a (rows, len(columns)) array as CSV with a header, full float64 precision."""
    data = np.asarray(data, dtype=float)
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise ValueError(f"data has shape {data.shape}, expected (rows, {len(columns)}).")
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in data:
            writer.writerow(["" if math.isnan(v) else repr(float(v)) for v in row])


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray | np.generic) or hasattr(value, "__array__"):
        arr = np.asarray(value)
        return _jsonable(arr.tolist()) if arr.ndim else _jsonable(arr.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str, obj) -> None:
    """Write `obj` as indented JSON; arrays become lists, non-finite floats become null."""
    with open(path, "w") as handle:
        json.dump(_jsonable(obj), handle, indent=2)
        handle.write("\n")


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
