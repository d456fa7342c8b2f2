"""Log readers: one module per format, each returning `Channel`s with their stored unit.

`open_log` picks the reader by the file's suffix (and `dbc`): MDF (`.mf4`, `.mdf`, `.dat`)
through asammdf; a raw CAN log (`.asc`, `.blf`, `.log`, `.trc`, or `.mf4` bus logging when
DBC files are given) through python-can and cantools; CSV; Parquet (`.parquet`, `.pq`)
through pyarrow. The libraries are the optional extra `logs`, imported only when needed.
"""

import os
from collections.abc import Sequence

from ._base import Channel, ChannelInfo, LogFile, median_rate
from ._optional import INSTALL_HINT, require
from .can import CAN_SUFFIXES, CanLog
from .mdf import MdfLog
from .table import CsvLog, ParquetLog

MDF_SUFFIXES = (".mf4", ".mdf", ".dat")
TABLE_SUFFIXES = (".csv", ".parquet", ".pq")


def open_log(path: str, *, dbc: Sequence[str] = (), time: str = "t") -> LogFile:
    """Open a log with the reader its suffix (and `dbc`) calls for.

    Args:
        path: the log file. dbc: DBC files, for a raw CAN log (with `.mf4`: MDF4 bus
            logging). time: a table's time column.

    Returns:
        A `LogFile` (`MdfLog`, `CanLog`, `CsvLog` or `ParquetLog`).

    Raises:
        ValueError: a suffix no reader takes, DBC files with a table, or the reader's errors.

    Example:
        >>> open_log("drive.xlsx")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: log file 'drive.xlsx' is not MDF (.mf4, .mdf, .dat), a CAN log ...
    """
    suffix = os.path.splitext(str(path))[1].lower()
    if dbc and suffix in CAN_SUFFIXES:
        return CanLog(path, dbc)
    if suffix in MDF_SUFFIXES:
        return MdfLog(path)
    if suffix in CAN_SUFFIXES:
        return CanLog(path, dbc)  # raises: a raw CAN log needs --dbc
    if suffix in TABLE_SUFFIXES:
        if dbc:
            raise ValueError(f"--dbc decodes raw CAN logs; {path!r} is a table ({suffix}).")
        return CsvLog(path, time) if suffix == ".csv" else ParquetLog(path, time)
    raise ValueError(
        f"log file {str(path)!r} is not MDF ({', '.join(MDF_SUFFIXES)}), a CAN log "
        f"({', '.join(s for s in CAN_SUFFIXES if s != '.mf4')}, .mf4 with --dbc) or a table "
        f"({', '.join(TABLE_SUFFIXES)})."
    )


__all__ = [
    "CAN_SUFFIXES",
    "INSTALL_HINT",
    "MDF_SUFFIXES",
    "TABLE_SUFFIXES",
    "CanLog",
    "Channel",
    "ChannelInfo",
    "CsvLog",
    "LogFile",
    "MdfLog",
    "ParquetLog",
    "median_rate",
    "open_log",
    "require",
]
