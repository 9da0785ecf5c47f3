"""Quantities with units in case files.

A case value is either a bare number, taken in the SI unit of its key (``density = 1300`` is kg/m³),
or a string ``"<number> <unit>"`` whose unit must have the key's dimension
(``density = "1.3 g/cm3"``, ``velocity = "36 km/h"``). A unit of the wrong dimension is refused with
the key and the units it accepts.
"""
from __future__ import annotations

import math
import re

from .errors import InputError

#: dimension name -> {unit spelling: factor to SI}
UNITS: dict[str, dict[str, float]] = {
    "length": {"m": 1.0, "km": 1e3, "cm": 1e-2, "mm": 1e-3},
    "area": {"m2": 1.0, "m^2": 1.0, "km2": 1e6, "ha": 1e4},
    "volume": {"m3": 1.0, "m^3": 1.0},
    "density": {"kg/m3": 1.0, "kg/m^3": 1.0, "g/cm3": 1e3, "t/m3": 1e3},
    "speed": {"m/s": 1.0, "km/h": 1.0 / 3.6},
    "time": {"s": 1.0, "min": 60.0, "h": 3600.0},
    "angle": {"deg": math.pi / 180.0, "rad": 1.0},
    "pressure": {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6},
    "viscosity": {"Pa s": 1.0, "Pa*s": 1.0, "Pa.s": 1.0},
    "acceleration": {"m/s2": 1.0, "m/s^2": 1.0},
    "dimensionless": {"": 1.0, "1": 1.0},
}

SI_UNIT = {
    "length": "m", "area": "m2", "volume": "m3", "density": "kg/m3", "speed": "m/s", "time": "s",
    "angle": "rad", "pressure": "Pa", "viscosity": "Pa s", "acceleration": "m/s2", "dimensionless": "",
}

_QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*$")


def parse_quantity(value, dimension: str, *, key: str, file=None) -> float:
    """Convert a case value to a float in SI units.

    Parameters
    ----------
    value : float, int or str
        A number (already SI) or ``"<number> <unit>"``.
    dimension : str
        One of the keys of :data:`UNITS`.
    key : str
        Dotted case key, for the error message.
    file : path, optional
        Case file, for the error message.

    Returns
    -------
    float
        The value in the SI unit of ``dimension``.
    """
    if isinstance(value, bool):
        raise InputError(f"expected a number in {SI_UNIT[dimension] or 'no unit'}, got a boolean",
                         file=file, field=key)
    if isinstance(value, (int, float)):
        return float(value)
    if not isinstance(value, str):
        raise InputError(f"expected a number or a string like '10 {SI_UNIT[dimension]}', got {value!r}",
                         file=file, field=key)
    m = _QUANTITY.match(value)
    if not m:
        raise InputError(f"cannot read {value!r} as a quantity", file=file, field=key,
                         fix=f"write a number, optionally followed by a unit, e.g. '2.5 {SI_UNIT[dimension]}'")
    number, unit = float(m.group(1)), m.group(2)
    table = UNITS[dimension]
    if unit not in table:
        accepted = ", ".join(repr(u) for u in table if u) or "no unit"
        raise InputError(f"unit {unit!r} is not a unit of {dimension}", file=file, field=key,
                         fix=f"use one of {accepted} (a bare number is taken in {SI_UNIT[dimension] or 'no unit'})")
    return number * table[unit]
