"""Tables: CSV (as `vke_jax.io.logs` reads it) and Parquet (pyarrow), one shared time column.

A table's channels are its columns; their time base is the time column (default "t"; a
channel map names another with `[signals.t]`), as stored: the map's unit for `t` converts
it. CSV stores no units; a Parquet column may carry one in its field metadata (key "unit").
"""

import csv
from collections.abc import Sequence

import numpy as np

from ..logs import csv_blocks
from ._base import Channel, ChannelInfo, LogFile, median_rate, not_found
from ._optional import require

_ALL_ROWS = 1 << 62


class CsvLog(LogFile):
    """A CSV table with a header row (empty cells are NaN).

    Args:
        path: the file. time: the name of the time column.
    """

    timed = False

    def __init__(self, path: str, time: str = "t"):
        self.path, self.kind, self.time = str(path), "CSV", time
        try:
            with open(self.path, newline="") as handle:
                self._header = [h.strip() for h in next(csv.reader(handle), [])]
        except FileNotFoundError:
            raise ValueError(f"log file {self.path!r} does not exist.") from None
        except (OSError, csv.Error, UnicodeDecodeError) as err:
            raise ValueError(f"log file {self.path!r} is not a readable CSV file: {err}.") from None

    def names(self) -> list[str]:
        return [h for h in self._header if h != self.time]

    def _read(self, names):
        for n in (self.time, *names):
            if n not in self._header:
                raise not_found(n, self._header, self.where)
        needed = list(dict.fromkeys((self.time, *names)))
        blocks = list(csv_blocks(self.path, needed, _ALL_ROWS))
        if not blocks:
            return {c: np.zeros(0) for c in needed}
        return blocks[0]

    def info(self) -> list[ChannelInfo]:
        cols = self._read(self.names())
        rate = median_rate(cols[self.time])
        return [ChannelInfo(n, "", rate, int(np.isfinite(cols[n]).sum())) for n in self.names()]

    def channels(self, names: Sequence[str]) -> dict[str, Channel]:
        cols = self._read(names)
        return {n: Channel(n, "", cols[self.time], cols[n]) for n in names}


class ParquetLog(LogFile):
    """A Parquet table (pyarrow); nulls are NaN.

    Args:
        path: the file. time: the name of the time column.
    """

    timed = False

    def __init__(self, path: str, time: str = "t"):
        pq = require("pyarrow.parquet", "reading Parquet files")
        self.path, self.kind, self.time = str(path), "Parquet", time
        try:
            self._schema = pq.read_schema(self.path)
        except FileNotFoundError:
            raise ValueError(f"log file {self.path!r} does not exist.") from None
        except Exception as err:  # pyarrow raises ArrowInvalid and others
            raise ValueError(
                f"log file {self.path!r} is not a readable Parquet file: {err}"
            ) from None
        self._units = {}
        for field in self._schema:
            meta = field.metadata or {}
            self._units[field.name] = meta.get(b"unit", b"").decode()

    def names(self) -> list[str]:
        return [n for n in self._schema.names if n != self.time]

    def _read(self, names):
        pa = require("pyarrow", "reading Parquet files")
        pq = require("pyarrow.parquet", "reading Parquet files")
        for n in (self.time, *names):
            if n not in self._schema.names:
                raise not_found(n, self._schema.names, self.where)
        needed = list(dict.fromkeys((self.time, *names)))
        table = pq.read_table(self.path, columns=needed)
        out = {}
        for n in needed:
            try:
                column = table.column(n).cast(pa.float64())
            except Exception:  # pyarrow.ArrowInvalid / ArrowNotImplementedError
                raise ValueError(
                    f"column {n!r} of {self.where} holds {table.column(n).type} values, not "
                    "numbers."
                ) from None
            out[n] = np.asarray(column.to_numpy(zero_copy_only=False), float)
        return out

    def info(self) -> list[ChannelInfo]:
        cols = self._read(self.names())
        rate = median_rate(cols[self.time])
        return [ChannelInfo(n, self._units[n], rate, int(np.isfinite(cols[n]).sum()))
                for n in self.names()]  # fmt: skip

    def channels(self, names: Sequence[str]) -> dict[str, Channel]:
        cols = self._read(names)
        return {n: Channel(n, self._units[n], cols[self.time], cols[n]) for n in names}


__all__ = ["CsvLog", "ParquetLog"]
