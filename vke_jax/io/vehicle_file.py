"""Your own car: a TOML file of `VehicleParams` fields and a `[tire]` table of
`BurckhardtParams`, checked by the classes themselves (the same messages)::

    m = 1520.0        # kg
    Iz = 2450.0       # kg m^2
    Lf = 1.05         # m
    Lr = 1.60
    Rw = 0.315
    [tire]
    c1 = 1.2801       # dry asphalt
    c2 = 23.99
    c3 = 0.52

Fields left out keep the defaults (the thesis' car, Table 1 and 2); all values are SI.
"""

import dataclasses
import difflib
from typing import NamedTuple, get_args

from ..vehicle.params import BurckhardtParams, PitchModel, VehicleParams, ZeroSlipRule
from .files import read_toml

# The static string options and their choices (checked here: under a runtime type checker
# the classes' Literal annotations would reject a bad one before their own message).
_STRINGS = {"pitch_model": get_args(PitchModel), "zero_slip": get_args(ZeroSlipRule)}


class VehicleFile(NamedTuple):
    """A vehicle file as read.

    Attributes:
        vehicle: the VehicleParams. tire: the BurckhardtParams (the default's when the file
            has no [tire] table). path: the file. has_tire: the file has a [tire] table.
    """

    vehicle: VehicleParams
    tire: BurckhardtParams
    path: str
    has_tire: bool

    def record(self) -> dict:
        """Every parameter used (file values and defaults), for the output's record."""

        def plain(obj):
            return {f.name: (getattr(obj, f.name) if f.name in _STRINGS
                             else float(getattr(obj, f.name)))
                    for f in dataclasses.fields(obj)}  # fmt: skip

        return {"file": self.path, "vehicle": plain(self.vehicle), "tire": plain(self.tire)}


def _build(cls, values: dict, where: str):
    fields = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in values.items():
        if key not in fields:
            close = difflib.get_close_matches(key, fields, n=3)
            hint = f" (did you mean {close}?)" if close else ""
            raise ValueError(f"{where}: unknown field {key!r}{hint}; {cls.__name__} has {fields}.")
        if key in _STRINGS:
            if value not in _STRINGS[key]:
                choices = " or ".join(repr(c) for c in _STRINGS[key])
                raise ValueError(f"{where}: {key} must be {choices}, got {value!r}.")
            kwargs[key] = value
        elif isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where}: {cls.__name__}.{key} must be a number (SI units), got "
                             f"{value!r}.")  # fmt: skip
        else:
            kwargs[key] = float(value)
    try:
        return cls(**kwargs)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None


def parse_vehicle(data: dict, source: str = "vehicle file") -> VehicleFile:
    """A vehicle from parsed TOML data (VehicleParams fields, optional "tire" table).

    Raises:
        ValueError: an unknown field (with the closest names), a value that is not a number,
            or the classes' own checks (e.g. "VehicleParams.m must be > 0").

    Example:
        >>> parse_vehicle({"m": 1500, "tire": {"c1": 1.2}}).vehicle.m
        1500.0
        >>> parse_vehicle({"m": -1.0})  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: vehicle file: VehicleParams.m must be > 0, got -1.0. Masses and ...
    """
    data = dict(data)
    tire = data.pop("tire", None)
    if tire is not None and not isinstance(tire, dict):
        raise ValueError(f"{source}: tire must be a table [tire] of BurckhardtParams fields.")
    vehicle = _build(VehicleParams, data, source)
    tire_params = _build(BurckhardtParams, tire or {}, f"{source}, [tire]")
    return VehicleFile(vehicle, tire_params, source, tire is not None)


def load_vehicle(path: str) -> VehicleFile:
    """Read a vehicle TOML file (see the module docstring); `path` names it in messages.

    Raises:
        ValueError: a missing or unparsable file, or `parse_vehicle`'s errors.
    """
    data = read_toml(path, "vehicle file")
    return parse_vehicle(data, f"vehicle file {path!r}")._replace(path=str(path))


__all__ = ["VehicleFile", "load_vehicle", "parse_vehicle"]
