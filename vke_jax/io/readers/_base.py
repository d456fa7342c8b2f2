"""What every log reader returns: channels with their stored unit and their own time base."""

import abc
import difflib
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np


class Channel(NamedTuple):
    """One channel of a log, as stored (not converted).

    Attributes:
        name: the channel's name in the file (a DBC signal: "MESSAGE.SIGNAL").
        unit: the unit the file stores with it ("" when it gives none).
        t: (n,) its sample times [s] (a table's time column as stored, see `LogFile.timed`).
        values: (n,) float64 samples, NaN where the file marks a sample invalid or empty.
    """

    name: str
    unit: str
    t: np.ndarray
    values: np.ndarray


class ChannelInfo(NamedTuple):
    """A channel as `vke estimate --list-channels` prints it.

    Attributes:
        name: the channel's name. unit: its stored unit ("" if none).
        rate: 1 / the median sample interval [Hz] (NaN with fewer than two samples).
        samples: the number of samples.
    """

    name: str
    unit: str
    rate: float
    samples: int


def median_rate(t: np.ndarray) -> float:
    """1 / the median interval of sample times `t` (n,) [Hz]; NaN for n < 2 or no spacing.

    Example:
        >>> median_rate(np.array([0.0, 0.01, 0.02, 0.04]))
        100.0
    """
    t = np.asarray(t, float)
    if t.size < 2:
        return float("nan")
    dt = float(np.median(np.diff(t)))
    return float(f"{1.0 / dt:.9g}") if dt > 0 else float("nan")


def not_found(name: str, names: Sequence[str], where: str) -> ValueError:
    """The error for a channel `name` missing from a file, with the closest names it has."""
    close = difflib.get_close_matches(name, list(names), n=5, cutoff=0.5)
    hint = f"closest names: {close}" if close else f"it has {len(names)} channels"
    return ValueError(
        f"channel {name!r} is not in {where} ({hint}; `vke estimate --list-channels FILE` "
        "lists them all)."
    )


class LogFile(abc.ABC):
    """An opened log file: its channels by name.

    Attributes:
        path: the file. kind: its format in words ("MDF 4.10", "CAN log (.asc)", "CSV").
        timed: True when each channel carries its own time base in seconds (MDF, CAN);
            False for a table (CSV, Parquet), whose channels share a time column that the
            channel map names (`[signals.t]`, default the column "t") with its unit.
    """

    path: str
    kind: str
    timed: bool = True

    @property
    def where(self) -> str:
        """How messages name the file."""
        return f"{self.kind} file {self.path!r}"

    @abc.abstractmethod
    def names(self) -> list[str]:
        """The names of the file's numeric channels."""

    @abc.abstractmethod
    def info(self) -> list[ChannelInfo]:
        """Name, stored unit, rate and sample count of each channel."""

    @abc.abstractmethod
    def channels(self, names: Sequence[str]) -> dict[str, Channel]:
        """The named channels ({name: Channel}); ValueError naming a missing one."""

    def unit(self, name: str) -> str:
        """The unit the file stores for channel `name` ("" when none)."""
        return self.channels([name])[name].unit


__all__ = ["Channel", "ChannelInfo", "LogFile", "median_rate", "not_found"]
