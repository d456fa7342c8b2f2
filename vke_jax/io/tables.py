"""Tables and summaries: CSV with full float64 precision and NaN as an empty cell, JSON."""

import csv
import json
import math
from collections.abc import Iterable, Sequence

import numpy as np

from .files import atomic_open


def format_cell(value: float) -> str:
    """A float as a CSV cell: `repr` (round-trips float64), the empty string for NaN/inf."""
    value = float(value)
    return repr(value) if math.isfinite(value) else ""


def write_rows(handle, rows: Iterable[Sequence]) -> None:
    """Write rows of cells to an open text file; floats via `format_cell`, others as str."""
    writer = csv.writer(handle)
    writer.writerows(
        [format_cell(v) if isinstance(v, float | np.floating) else v for v in row] for row in rows
    )


def write_csv(path: str, columns: Sequence[str], data: np.ndarray) -> None:
    """Write a (rows, len(columns)) array as CSV with a header, full float64 precision."""
    data = np.asarray(data, dtype=float)
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise ValueError(f"data has shape {data.shape}, expected (rows, {len(columns)}).")
    with atomic_open(path, newline="") as handle:
        csv.writer(handle).writerow(columns)
        writer = csv.writer(handle)
        writer.writerows([format_cell(v) for v in row] for row in data)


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
    with atomic_open(path) as handle:
        json.dump(_jsonable(obj), handle, indent=2)
        handle.write("\n")
