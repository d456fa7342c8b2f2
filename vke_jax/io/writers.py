"""The estimate table written by the `--out` suffix: CSV, Parquet (pyarrow) or MDF4 (asammdf).

Every format holds the same float64 columns (`workflows.logs.output_columns`): CSV with full
precision and NaN as an empty cell; Parquet with each column's unit in its field metadata
(key "unit"); MDF4 with one channel per column on the time base `t`, units stored. Each is
written atomically (a failure leaves no half-written file).
"""

import os
from collections.abc import Sequence

import numpy as np

from .._constants import UNITS
from .files import atomic_open
from .readers import require
from .tables import write_csv

OUTPUT_SUFFIXES = (".csv", ".parquet", ".mf4")


def _unit(column: str) -> str:
    if column == "t":
        return "s"
    return UNITS.get(column.removesuffix("_std"), "")


def check_output_suffix(path: str) -> str:
    """The lower-case suffix of an output path, one of `OUTPUT_SUFFIXES`.

    Raises:
        ValueError: another suffix.

    Example:
        >>> check_output_suffix("drive_estimate.parquet")
        '.parquet'
    """
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise ValueError(f"--out {path!r}: the suffix must be one of {list(OUTPUT_SUFFIXES)}.")
    return suffix


def write_table(path: str, columns: Sequence[str], table: np.ndarray) -> None:
    """Write a (rows, len(columns)) float64 table in the format the suffix of `path` names.

    Args:
        path: `.csv`, `.parquet` or `.mf4`. columns: names, "t" [s] first.
        table: (rows, len(columns)) values, SI units, NaN where none.
    """
    suffix = check_output_suffix(path)
    table = np.asarray(table, float)
    columns = list(columns)
    if suffix == ".csv":
        write_csv(path, columns, table)
    elif suffix == ".parquet":
        pa = require("pyarrow", "writing Parquet files")
        pq = require("pyarrow.parquet", "writing Parquet files")
        fields = [pa.field(c, pa.float64(), metadata={"unit": _unit(c)}) for c in columns]
        arrow = pa.Table.from_arrays([pa.array(table[:, i]) for i in range(len(columns))],
                                     schema=pa.schema(fields))  # fmt: skip
        with atomic_open(path, "wb") as handle:
            pq.write_table(arrow, handle)
    else:
        asammdf = require("asammdf", "writing MDF files")
        t = table[:, columns.index("t")]
        mdf = asammdf.MDF(version="4.10")
        signals = [asammdf.Signal(table[:, i], t, name=c, unit=_unit(c))
                   for i, c in enumerate(columns) if c != "t"]  # fmt: skip
        mdf.append(signals, comment="vke_jax estimates")
        # asammdf saves to a path, not a handle: a temporary .mf4 next to `path`, then
        # os.replace, so a failure leaves no half-written file.
        tmp = os.path.join(os.path.dirname(os.path.abspath(path)),
                           f".{os.path.basename(path)}.{os.getpid()}.tmp.mf4")  # fmt: skip
        try:
            saved = mdf.save(tmp, overwrite=True)
            mdf.close()
            os.replace(saved, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)


__all__ = ["OUTPUT_SUFFIXES", "check_output_suffix", "write_table"]
