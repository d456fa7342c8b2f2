"""File I/O on top of the core: output paths, CSV/JSON tables, parameter files.

Nothing in the core (vehicle, filters, estimators, evaluation, workflows' computations)
imports this package; the CLI and the workflows' file-level entry points do.
"""

from .files import atomic_open, ensure_writable_dir, ensure_writable_file, staged_dir
from .params import load_filter_params, save_filter_params
from .tables import format_cell, write_csv, write_json, write_rows

__all__ = [
    "atomic_open",
    "ensure_writable_dir",
    "ensure_writable_file",
    "format_cell",
    "load_filter_params",
    "save_filter_params",
    "staged_dir",
    "write_csv",
    "write_json",
    "write_rows",
]
