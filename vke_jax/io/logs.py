"""Reading sensor logs: CSV files in blocks, mappings of arrays, pandas DataFrames.

This module only reads: it finds the needed columns by header name, parses the cells
(an empty cell, "nan" or "na" is NaN: a missing value) and returns float64 columns. What the
values must satisfy (increasing times, present inputs, SI units) is checked by
`vke_jax.workflows.logs`, which also runs the estimators on them.
"""

import csv
import math
from collections.abc import Iterator, Mapping, Sequence

import numpy as np


def header_index(header: Sequence[str], needed: Sequence[str], source: str) -> dict[str, int]:
    """Position of each needed column in a header (names stripped, any order, extras ignored).

    Args:
        header: the column names as read. needed: the names to find.
        source: how messages name the log (e.g. "log file 'drive.csv'").

    Returns:
        {column: index into `header`}.

    Raises:
        ValueError: a needed column that is missing or appears twice.
    """
    # A byte-order mark (Excel's "CSV UTF-8") is not part of the first name.
    names = [str(h).strip().lstrip("\ufeff").strip() for h in header]
    seen = set()
    for n in names:
        if n in needed and n in seen:
            raise ValueError(f"{source}: the column {n!r} appears twice in the header.")
        seen.add(n)
    missing = [c for c in needed if c not in names]
    if missing:
        raise ValueError(
            f"{source}: missing column(s) {missing}; a log needs {list(needed)} (SI units, "
            f"header row, any order); found {names}."
        )
    return {c: names.index(c) for c in needed}


def parse_cell(text: str, column: str, where: str) -> float:
    """A CSV cell as a float; empty, "nan" or "na" (any case) is NaN.

    Args:
        text: the cell. column: its column name. where: its place ("line 7") for messages.

    Raises:
        ValueError: a cell that is not a number (e.g. with a unit suffix).
    """
    text = text.strip()
    if text == "" or text.lower() in ("nan", "na"):
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ValueError(
            f"{where}: column {column!r} holds {text!r}, not a number (use SI units without "
            "unit suffixes; leave the cell empty for a missing value)."
        ) from None


def csv_blocks(
    path: str, needed: Sequence[str], chunk_rows: int
) -> Iterator[dict[str, np.ndarray]]:
    """The needed columns of a CSV log, `chunk_rows` data rows at a time (not validated).

    Blank lines (every cell empty) are skipped; the last block may be shorter. A data row
    on line k of the file (the header is line 1) is reported as "line k".

    Args:
        path: the CSV file (header row first). needed: the column names to read.
        chunk_rows: rows per block (>= 1).

    Yields:
        {column: (rows,) float64 array}, NaN where a cell is empty.

    Raises:
        ValueError: a missing, empty or unreadable file, a missing or repeated column, a
            row with fewer cells than the header, or a cell that is not a number.
    """
    try:
        # utf-8-sig: a leading byte-order mark is dropped (and plain UTF-8 read as usual).
        handle = open(path, newline="", encoding="utf-8-sig")
    except FileNotFoundError:
        raise ValueError(f"log file {path!r} does not exist.") from None
    except OSError as err:
        raise ValueError(f"cannot read log file {path!r}: {err.strerror}.") from None
    with handle:
        reader = csv.reader(handle)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"log file {path!r} is empty (it needs a header row).") from None
        except (csv.Error, UnicodeDecodeError) as err:
            raise ValueError(f"log file {path!r} is not a readable CSV file: {err}.") from None
        index = header_index(header, needed, f"log file {path!r}")
        width = max(index.values()) + 1
        rows, lines = [], []
        line = 1
        try:
            for row in reader:
                line += 1
                if not row or (not row[0].strip() and all(not c.strip() for c in row)):
                    continue  # a blank line (e.g. at the end of the file) carries nothing
                if len(row) < width:
                    raise ValueError(
                        f"line {line} of {path!r} has {len(row)} cells, fewer than the header says."
                    )
                rows.append(row)
                lines.append(line)
                if len(rows) == chunk_rows:
                    yield _parse_block(rows, lines, needed, index)
                    rows, lines = [], []
        except (csv.Error, UnicodeDecodeError) as err:
            raise ValueError(
                f"log file {path!r}, line {line}: not readable as CSV: {err}."
            ) from None
        if rows:
            yield _parse_block(rows, lines, needed, index)


def _parse_block(rows, lines, needed, index) -> dict[str, np.ndarray]:
    """The needed columns of a block of CSV rows as float64 arrays (`parse_cell`'s rules)."""
    block = {}
    for c in needed:
        j = index[c]
        cells = [row[j] for row in rows]
        try:
            # numpy's float() of every cell in one call; an empty or "na" cell, or one that
            # is not a number, takes the cell-by-cell path (its NaNs and its messages).
            block[c] = np.array(cells, dtype=float)
        except ValueError:
            block[c] = np.array([parse_cell(text, c, f"line {k}")
                                 for text, k in zip(cells, lines, strict=True)], float)  # fmt: skip
    return block


def as_columns(data, needed: Sequence[str]) -> dict[str, np.ndarray]:
    """The needed columns of a mapping of arrays or a pandas DataFrame, as float64 arrays.

    Args:
        data: {column name: (T,) array-like} or a pandas DataFrame (extra columns ignored;
            NaN or None is a missing value).
        needed: the column names to take.

    Returns:
        {column: (T,) float64 array}.

    Raises:
        ValueError: another type of `data`, a missing or repeated column, a column that is
            not 1-D or not as long as the first, or a value that is not a number (by row).
    """
    if hasattr(data, "columns") and hasattr(data, "to_numpy"):  # a pandas DataFrame
        names = [str(c) for c in data.columns]
        get = lambda c: data[c].to_numpy()  # noqa: E731
    elif isinstance(data, Mapping):
        names = [str(c) for c in data.keys()]
        get = lambda c: data[c]  # noqa: E731
    else:
        raise ValueError(
            "a log must be a mapping of column name -> array or a pandas DataFrame, got "
            f"{type(data).__name__}."
        )
    header_index(names, needed, "log")
    cols, length = {}, None
    for c in needed:
        raw = np.asarray(get(c))
        if raw.ndim != 1:
            raise ValueError(f"log column {c!r} must be 1-D, got shape {raw.shape}.")
        if length is not None and raw.shape[0] != length:
            raise ValueError(
                f"log column {c!r} has {raw.shape[0]} rows, {needed[0]!r} has {length}."
            )
        length = raw.shape[0]
        try:
            cols[c] = np.asarray(raw, float)
        except (TypeError, ValueError):
            for i, v in enumerate(raw):
                try:
                    float(np.nan if v is None else v)
                except (TypeError, ValueError):
                    raise ValueError(
                        f"row {i}: column {c!r} holds {v!r}, not a number (use SI units; "
                        "NaN or None for a missing value)."
                    ) from None
            cols[c] = np.array([np.nan if v is None else float(v) for v in raw])
    return cols


__all__ = ["as_columns", "csv_blocks", "header_index", "parse_cell"]
