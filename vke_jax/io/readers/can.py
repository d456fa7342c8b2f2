"""Raw CAN logs (what python-can reads: `.asc`, `.blf`, `.log` candump, `.trc`, MDF4 bus
logging `.mf4`) decoded into signals with one or more DBC files through cantools.

A decoded signal is the channel "MESSAGE.SIGNAL"; its plain name "SIGNAL" works too when no
other message has a signal of that name. Its unit is the DBC's, its time base the times of
the frames that carry it (python-can's: relative to the measurement start for `.asc`).
Frames no DBC describes, error and remote frames are skipped; a frame that does not decode
(too short for its message) is skipped and counted in `CanLog.undecoded`.
"""

import math
import os
from collections.abc import Sequence

import numpy as np

from ._base import Channel, ChannelInfo, LogFile, median_rate, not_found
from ._optional import require

CAN_SUFFIXES = (".asc", ".blf", ".log", ".trc", ".mf4")


def _load_dbc(path: str):
    cantools = require("cantools", "decoding CAN logs with a DBC")
    if not os.path.exists(path):
        raise ValueError(f"DBC file {path!r} does not exist.")
    try:
        return cantools.database.load_file(path, database_format="dbc")
    except Exception as err:  # cantools raises several parse errors
        raise ValueError(f"DBC file {path!r} is not a readable DBC file ({err}).") from None


class CanLog(LogFile):
    """A raw CAN log decoded with DBC files (see the module docstring).

    Args:
        path: the log. dbc: one or more DBC files (a frame id in two of them is an error).

    Raises:
        ValueError: a missing or unreadable log or DBC, no DBC given, a frame id that two
            DBC files define, or python-can / cantools not installed.
    """

    timed = True

    def __init__(self, path: str, dbc: Sequence[str]):
        self.path = str(path)
        self.kind = f"CAN log ({os.path.splitext(self.path)[1].lower()})"
        if not dbc:
            raise ValueError(f"{self.where} holds raw CAN frames: give --dbc FILE.dbc.")
        can = require("can", "reading CAN logs")
        self.dbc = tuple(str(p) for p in dbc)
        messages = {}  # (frame id, extended) -> (dbc path, cantools Message)
        for p in self.dbc:
            for m in _load_dbc(p).messages:
                key = (m.frame_id, bool(m.is_extended_frame))
                if key in messages:
                    raise ValueError(
                        f"frame id 0x{m.frame_id:X} is defined in {messages[key][0]!r} "
                        f"({messages[key][1].name}) and in {p!r} ({m.name}); give each "
                        "frame once."
                    )
                messages[key] = (p, m)
        self._messages = {m.name: (p, m) for p, m in messages.values()}
        times = {m.name: [] for _, m in messages.values()}
        decoded = {m.name: [] for _, m in messages.values()}
        self.undecoded = 0
        self.unknown_ids: set[int] = set()
        if not os.path.exists(self.path):
            raise ValueError(f"log file {self.path!r} does not exist.")
        try:
            with can.LogReader(self.path) as reader:
                for frame in reader:
                    if frame.is_error_frame or frame.is_remote_frame:
                        continue
                    key = (frame.arbitration_id, bool(frame.is_extended_id))
                    if key not in messages:
                        self.unknown_ids.add(frame.arbitration_id)
                        continue
                    _, m = messages[key]
                    try:
                        values = m.decode(bytes(frame.data), decode_choices=False)
                    except Exception:  # a frame shorter than its message, a bad multiplexer
                        self.undecoded += 1
                        continue
                    times[m.name].append(float(frame.timestamp))
                    decoded[m.name].append(values)
        except ValueError as err:
            raise ValueError(
                f"log file {self.path!r} is not a CAN log python-can reads "
                f"({', '.join(CAN_SUFFIXES)}): {err}"
            ) from None
        except Exception as err:
            raise ValueError(
                f"log file {self.path!r} is not readable as a CAN log ({type(err).__name__}: "
                f"{err})."
            ) from None
        self._channels: dict[str, Channel] = {}
        self._empty: dict[str, str] = {}  # DBC signals with no frame: full name -> message
        plain: dict[str, list[str]] = {}
        for name, (_, m) in self._messages.items():
            t = np.asarray(times[name], float)
            for sig in m.signals:
                full = f"{name}.{sig.name}"
                plain.setdefault(sig.name, []).append(full)
                if t.size == 0:
                    self._empty[full] = name
                    continue
                v = np.array([_number(d.get(sig.name)) for d in decoded[name]], float)
                self._channels[full] = Channel(full, str(sig.unit or ""), t, v)
        self._plain = {s: fulls[0] for s, fulls in plain.items() if len(fulls) == 1}
        self._ambiguous = {s: fulls for s, fulls in plain.items() if len(fulls) > 1}

    def _resolve(self, name: str) -> str:
        if name in self._ambiguous:
            raise ValueError(
                f"DBC signal {name!r} is in several messages {self._ambiguous[name]}; name "
                "one as MESSAGE.SIGNAL in the channel map."
            )
        full = self._plain.get(name, name)
        if full in self._empty:
            p, m = self._messages[self._empty[full]]
            seen = ", ".join(f"0x{i:X}" for i in sorted(self.unknown_ids)[:8])
            raise ValueError(
                f"DBC signal {full!r} (frame 0x{m.frame_id:X} in {p!r}) is carried by no "
                f"frame of {self.where}" + (f" (frames no DBC describes: {seen})." if seen else ".")
            )
        if full not in self._channels:
            raise not_found(name, self.names(), f"{self.where} decoded with {list(self.dbc)}")
        return full

    def names(self) -> list[str]:
        return list(self._channels)

    def info(self) -> list[ChannelInfo]:
        return [ChannelInfo(c.name, c.unit, median_rate(c.t), c.t.size)
                for c in self._channels.values()]  # fmt: skip

    def channels(self, names: Sequence[str]) -> dict[str, Channel]:
        out = {}
        for n in names:
            c = self._channels[self._resolve(n)]
            out[n] = c._replace(name=n)
        return out


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


__all__ = ["CAN_SUFFIXES", "CanLog"]
