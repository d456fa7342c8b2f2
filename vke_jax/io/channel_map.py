"""Channel maps: which channels of a log file are the filter's signals, and in which units.

A map is a TOML file (read with the standard library's `tomllib`)::

    [signals.delta]
    channel = "SteeringWheelAngle"   # a channel of the file, or a DBC signal ("MSG.SIG")
    unit = "deg"                     # the unit of the stored values (any pint unit)
    factor = 0.0625                  # optional, applied after conversion to SI
    [signals.omega_f]
    channel = ["WheelSpeedFL", "WheelSpeedFR"]   # several channels: their mean
    unit = "km/h"                    # a speed: divided by the wheel radius Rw

Signals and their SI units are `SIGNAL_UNITS`. Units are converted by pint; `unit` may be
left out when the file stores a unit pint reads. A `unit` that contradicts the unit the file
stores for the channel is an error (file units "g"/"G" are read as standard gravity, "U/min"
and "1/min" as rpm, as measurement systems write them; pint itself reads "1/min" as 1/60 Hz,
not revolutions: write "rpm"). Several channels are averaged sample by sample; the second
and later are linearly interpolated onto the first one's times when their time bases differ
(NaN outside their span). A table (CSV, Parquet) may name its time column and unit with
`[signals.t]`; MDF and CAN files take `t` from each channel's own time base.
"""

import functools
import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from .files import read_toml
from .readers import LogFile, require

# The SI unit of each signal the estimators read (`vke_jax.workflows.logs`).
SIGNAL_UNITS = {
    "t": "s",
    "delta": "rad",
    "omega_f": "rad/s",
    "omega_r": "rad/s",
    "r": "rad/s",
    "ax": "m/s^2",
    "ay": "m/s^2",
    "Tb": "N*m",
}
_KINDS = {
    "t": "a time (s, ms)",
    "delta": "an angle (rad, deg)",
    "omega_f": "a wheel speed (rad/s, rpm) or a wheel surface speed (km/h, m/s)",
    "omega_r": "a wheel speed (rad/s, rpm) or a wheel surface speed (km/h, m/s)",
    "r": "an angular rate (rad/s, deg/s)",
    "ax": "an acceleration (m/s^2, standard_gravity)",
    "ay": "an acceleration (m/s^2, standard_gravity)",
    "Tb": "a torque (N*m)",
}
_WHEEL_SPEEDS = ("omega_f", "omega_r")
# Units as measurement systems store them, where pint reads the text otherwise.
FILE_UNIT_ALIASES = {"g": "standard_gravity", "G": "standard_gravity", "U/min": "rpm",
                     "1/min": "rpm", "Nm": "N*m", "kmh": "km/h", "kph": "km/h"}  # fmt: skip
_KEYS = ("channel", "unit", "factor")


class SignalMap(NamedTuple):
    """One signal of a channel map.

    Attributes:
        signal: the filter's signal ("delta", "omega_f", ...).
        channels: the file's channel name(s); several are averaged.
        unit: the unit the values are stored in (None: the file's own).
        factor: multiplies the value after conversion to SI (1 / steering ratio, -1, ...).
    """

    signal: str
    channels: tuple[str, ...]
    unit: str | None
    factor: float


class ChannelMap(NamedTuple):
    """A parsed channel map: {signal: SignalMap}, and where it came from (for messages)."""

    signals: dict[str, SignalMap]
    source: str

    def to_dict(self) -> dict:
        """The map as plain data (for the output's record of what was used)."""
        return {s: {"channel": list(m.channels), "unit": m.unit, "factor": m.factor}
                for s, m in self.signals.items()}  # fmt: skip


def parse_channel_map(data: Mapping, source: str = "channel map") -> ChannelMap:
    """A channel map from parsed TOML data ({"signals": {signal: {channel, unit, factor}}}).

    Args:
        data: the TOML document as a dict. source: how messages name the map.

    Returns:
        A `ChannelMap`.

    Raises:
        ValueError: naming the signal or key that is wrong.

    Example:
        >>> m = parse_channel_map({"signals": {"ax": {"channel": "LongAccel", "unit": "deg"}}})
        >>> m.signals["ax"]
        SignalMap(signal='ax', channels=('LongAccel',), unit='deg', factor=1.0)
    """
    extra = sorted(set(data) - {"signals"})
    if extra:
        raise ValueError(f"{source}: unknown table(s) {extra}; a map has only [signals.NAME].")
    signals = data.get("signals")
    if not isinstance(signals, Mapping) or not signals:
        raise ValueError(f"{source} has no [signals.NAME] tables (e.g. [signals.delta]).")
    out = {}
    for name, entry in signals.items():
        where = f"{source}, [signals.{name}]"
        if name not in SIGNAL_UNITS:
            raise ValueError(f"{where}: unknown signal; the signals are {list(SIGNAL_UNITS)}.")
        if not isinstance(entry, Mapping):
            raise ValueError(f'{where} must be a table (channel = "...", unit = "...").')
        bad = sorted(set(entry) - set(_KEYS))
        if bad:
            raise ValueError(f"{where}: unknown key(s) {bad}; the keys are {list(_KEYS)}.")
        channel = entry.get("channel")
        channels = (channel,) if isinstance(channel, str) else channel
        if (not isinstance(channels, list | tuple) or not channels
                or not all(isinstance(c, str) and c for c in channels)):  # fmt: skip
            raise ValueError(f"{where}: channel must be a name or a list of names: {channel!r}.")
        unit = entry.get("unit")
        if unit is not None and not isinstance(unit, str):
            raise ValueError(f'{where}: unit must be a string like "deg", got {unit!r}.')
        factor = entry.get("factor", 1.0)
        if (
            isinstance(factor, bool)
            or not isinstance(factor, int | float)
            or not (math.isfinite(factor) and factor != 0)
        ):
            raise ValueError(f"{where}: factor must be a finite non-zero number, got {factor!r}.")
        if name == "t" and len(channels) != 1:
            raise ValueError(f"{where}: the time is one column, got {list(channels)}.")
        out[name] = SignalMap(name, tuple(channels), unit, float(factor))
    return ChannelMap(out, source)


def load_channel_map(path: str) -> ChannelMap:
    """Read a channel map TOML file (see the module docstring).

    Raises:
        ValueError: a missing or unparsable file, or `parse_channel_map`'s errors.
    """
    data = read_toml(path, "channel map")
    return parse_channel_map(data, f"channel map {path!r}")


def check_needed(cmap: ChannelMap, needed: Sequence[str], *, timed: bool, who: str) -> None:
    """Every needed signal is mapped; a file with its own time bases maps no `t`.

    Args:
        cmap: the map. needed: the signals the estimator needs (`t` first or not at all).
        timed: the file's channels carry their own time (MDF, CAN). who: the estimator, for
            the message ("the 'nd' estimator").
    """
    missing = [s for s in needed if s != "t" and s not in cmap.signals]
    if missing:
        raise ValueError(
            f"{cmap.source} does not map {missing}, which {who} needs (it maps "
            f"{list(cmap.signals)}); add [signals.{missing[0]}] with channel and unit."
        )
    if timed and "t" in cmap.signals:
        raise ValueError(
            f"{cmap.source} maps [signals.t], but MDF and CAN channels carry their own time "
            "bases; drop [signals.t]."
        )


@functools.cache
def _registry():
    pint = require("pint", "converting units")
    return pint.UnitRegistry()


def _quantity(unit: str):
    """pint's Quantity 1 `unit`, or None when pint does not read it."""
    ureg = _registry()
    try:
        return ureg.Quantity(1.0, unit)
    except Exception:  # pint raises UndefinedUnitError, DimensionalityError, syntax errors
        return None


def si_scale(unit: str, signal: str, *, Rw: float, where: str) -> float:
    """The factor that takes values of `signal` stored in `unit` to its SI unit.

    A wheel speed given as a speed (km/h, m/s) is divided by the wheel radius `Rw` [m].

    Raises:
        ValueError: a unit pint does not know or of the wrong dimension for the signal.

    Example:
        >>> round(si_scale("deg", "delta", Rw=0.33, where="map"), 6)
        0.017453
        >>> round(si_scale("km/h", "omega_f", Rw=0.33, where="map"), 6)
        0.841751
    """
    q = _quantity(unit)
    if q is None:
        raise ValueError(f"{where}: pint does not know the unit {unit!r}; {signal} needs "
                         f"{_KINDS[signal]}.")  # fmt: skip
    target = _quantity(SIGNAL_UNITS[signal])
    if q.dimensionality == target.dimensionality:
        return float(q.to(target.units).magnitude)
    speed = _quantity("m/s")
    if signal in _WHEEL_SPEEDS and q.dimensionality == speed.dimensionality:
        return float(q.to(speed.units).magnitude) / float(Rw)
    raise ValueError(
        f"{where}: the unit {unit!r} is {q.dimensionality}; {signal} needs {_KINDS[signal]}."
    )


def check_stored_unit(map_unit: str, file_unit: str, *, where: str) -> None:
    """A map's `unit` agrees with the unit the file stores ("" or unreadable: no check).

    Raises:
        ValueError: the two units differ in dimension or in scale.

    Example:
        >>> check_stored_unit("km/h", "kph", where="map")
        >>> check_stored_unit("m/s^2", "g", where="map")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: map: the map says unit = 'm/s^2' but the file stores 'g' (standard_gravity); ...
    """
    if not file_unit:
        return
    alias = FILE_UNIT_ALIASES.get(file_unit, file_unit)
    stored, given = _quantity(alias), _quantity(map_unit)
    if stored is None or given is None:
        return
    same = stored.dimensionality == given.dimensionality and math.isclose(
        float(stored.to(given.units).magnitude), 1.0, rel_tol=1e-9
    )
    if not same:
        shown = repr(file_unit) + ("" if alias == file_unit else f" ({alias})")
        raise ValueError(
            f"{where}: the map says unit = {map_unit!r} but the file stores {shown}; correct "
            "unit in the map, or leave it out to use the file's."
        )


class MappedSignal(NamedTuple):
    """A signal read through a map, in SI units on its own time base.

    Attributes:
        t: (n,) sample times [s]. values: (n,) SI values (NaN: missing).
        source: how messages name it ("signal 'delta' (channel 'SWA' of MDF file 'x.mf4')").
    """

    t: np.ndarray
    values: np.ndarray
    source: str


def _mean_on_first(channels) -> tuple[np.ndarray, np.ndarray]:
    t = channels[0][0]
    parts = [channels[0][1]]
    for tc, vc in channels[1:]:
        if tc.shape == t.shape and np.array_equal(tc, t):
            parts.append(vc)
        else:
            ok = np.isfinite(vc)
            v = np.interp(t, tc[ok], vc[ok]) if ok.sum() >= 2 else np.full(t.shape, np.nan)
            v[(t < tc[0]) | (t > tc[-1])] = np.nan
            parts.append(v)
    return t, np.mean(parts, axis=0)


def read_signals(
    log: LogFile, cmap: ChannelMap, needed: Sequence[str], *, Rw: float
) -> dict[str, MappedSignal]:
    """The needed signals of a log through a map, in SI units on their own time bases.

    Args:
        log: the opened file (`vke_jax.io.readers.open_log`). cmap: the map.
        needed: the signals to read (`t` is taken from the time bases, not returned).
        Rw: wheel radius [m], for wheel speeds given as speeds.

    Returns:
        {signal: MappedSignal} for each needed signal other than `t`.

    Raises:
        ValueError: naming the signal, channel and file: a channel not in the file, a unit
            pint does not know, of the wrong dimension or contradicting the file's.
    """
    names = [c for s in needed if s != "t" for c in cmap.signals[s].channels]
    raw = log.channels(names)
    t_scale = 1.0
    if not log.timed:
        tmap = cmap.signals.get("t")
        t_unit = tmap.unit if tmap is not None and tmap.unit else "s"
        t_scale = si_scale(t_unit, "t", Rw=Rw, where=f"{cmap.source}, [signals.t]")
        if tmap is not None:
            t_scale *= tmap.factor
    out = {}
    for s in needed:
        if s == "t":
            continue
        m = cmap.signals[s]
        pieces = []
        for name in m.channels:
            ch = raw[name]
            where = f"signal {s!r} (channel {name!r} of {log.where})"
            unit = m.unit
            if unit is None:
                if not ch.unit or _quantity(FILE_UNIT_ALIASES.get(ch.unit, ch.unit)) is None:
                    stored = f"stores {ch.unit!r}" if ch.unit else "stores no unit"
                    raise ValueError(
                        f'{where}: the file {stored}; give unit = "..." in [signals.{s}] of '
                        f"{cmap.source} ({s} needs {_KINDS[s]})."
                    )
                unit = FILE_UNIT_ALIASES.get(ch.unit, ch.unit)
            scale = si_scale(unit, s, Rw=Rw, where=where)
            if m.unit is not None:
                check_stored_unit(unit, ch.unit, where=where)
            pieces.append((np.asarray(ch.t, float) * t_scale, np.asarray(ch.values) * scale))
        t, v = _mean_on_first(pieces)
        label = m.channels[0] if len(m.channels) == 1 else list(m.channels)
        out[s] = MappedSignal(t, v * m.factor, f"signal {s!r} (channel {label!r} of {log.where})")
    return out


__all__ = [
    "FILE_UNIT_ALIASES",
    "SIGNAL_UNITS",
    "ChannelMap",
    "MappedSignal",
    "SignalMap",
    "check_needed",
    "check_stored_unit",
    "load_channel_map",
    "parse_channel_map",
    "read_signals",
    "si_scale",
]
