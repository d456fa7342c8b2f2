"""ASAM MDF files (MDF4 `.mf4`, MDF3 `.mdf`, `.dat`) through asammdf: channels and units.

Each channel keeps its own time base (its group's master channel, in seconds); the master
channels themselves are not listed. A channel whose samples are not numbers (text, arrays)
is skipped. Samples the file marks invalid (MDF4 invalidation bits) are NaN.
"""

from collections.abc import Sequence

import numpy as np

from ._base import Channel, ChannelInfo, LogFile, median_rate, not_found
from ._optional import require


def _open(path: str):
    asammdf = require("asammdf", "reading MDF files")
    try:
        return asammdf.MDF(path)
    except FileNotFoundError:
        raise ValueError(f"log file {path!r} does not exist.") from None
    except Exception as err:  # asammdf raises MdfException and others for a non-MDF file
        raise ValueError(
            f"log file {path!r} is not a readable MDF file ({type(err).__name__}: {err})."
        ) from None


def _numeric(signal) -> bool:
    samples = np.asarray(signal.samples)
    return samples.ndim == 1 and samples.dtype.kind in "fiub"


def _as_channel(signal) -> Channel:
    values = np.asarray(signal.samples, float).copy()
    bits = getattr(signal, "invalidation_bits", None)
    if bits is not None:
        values[np.asarray(bits, bool)] = np.nan
    unit = signal.unit if isinstance(signal.unit, str) else str(signal.unit or "")
    return Channel(str(signal.name), unit.strip(), np.asarray(signal.timestamps, float), values)


class MdfLog(LogFile):
    """An MDF3/MDF4 file of channels (see the module docstring).

    Args:
        path: the file (`.mf4`, `.mdf`, `.dat`).

    Raises:
        ValueError: a missing file, a file asammdf cannot read, or asammdf not installed.
    """

    timed = True

    def __init__(self, path: str):
        self.path = str(path)
        mdf = _open(self.path)
        try:
            self.kind = f"MDF {mdf.version}"
            masters = {gp: ch for gp, ch in mdf.masters_db.items()}
            # name -> the first (group, index) that holds it, masters left out
            self._where: dict[str, tuple[int, int]] = {}
            for name, places in mdf.channels_db.items():
                for gp, ch in places:
                    if masters.get(gp) != ch and name not in self._where:
                        self._where[name] = (gp, ch)
        finally:
            mdf.close()

    def _signals(self, names):
        mdf = _open(self.path)
        try:
            return {n: mdf.get(n, *self._where[n]) for n in names}
        finally:
            mdf.close()

    def names(self) -> list[str]:
        return [i.name for i in self.info()]

    def info(self) -> list[ChannelInfo]:
        out = []
        for name, sig in self._signals(list(self._where)).items():
            if _numeric(sig):
                t = np.asarray(sig.timestamps, float)
                out.append(ChannelInfo(name, _as_channel(sig).unit, median_rate(t), t.size))
        return out

    def channels(self, names: Sequence[str]) -> dict[str, Channel]:
        for n in names:
            if n not in self._where:
                raise not_found(n, list(self._where), self.where)
        out = {}
        for name, sig in self._signals(list(dict.fromkeys(names))).items():
            if not _numeric(sig):
                raise ValueError(
                    f"channel {name!r} of {self.where} holds {np.asarray(sig.samples).dtype} "
                    "samples, not numbers."
                )
            out[name] = _as_channel(sig)
        return out


__all__ = ["MdfLog"]
