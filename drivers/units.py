"""Unit conversion at the edge: every driver returns mm, kN, kPa, mm³, mm/min and degrees.

A profile or register map names the unit the device speaks; ``to_base`` turns a device value into
the product's unit and ``from_base`` the reverse. Unknown units are rejected when the profile or
map is loaded, not when the first reading arrives.
"""
from __future__ import annotations

# unit -> (quantity, factor to the base unit of that quantity)
_UNITS: dict[str, tuple[str, float]] = {
    # length, base mm
    "mm": ("length", 1.0), "um": ("length", 1e-3), "m": ("length", 1e3), "in": ("length", 25.4),
    # force, base kN
    "kN": ("force", 1.0), "N": ("force", 1e-3), "lbf": ("force", 4.4482216152605e-3),
    # pressure, base kPa
    "kPa": ("pressure", 1.0), "Pa": ("pressure", 1e-3), "MPa": ("pressure", 1e3),
    "bar": ("pressure", 100.0), "psi": ("pressure", 6.894757293168),
    # volume, base mm³
    "mm3": ("volume", 1.0), "ul": ("volume", 1.0), "ml": ("volume", 1e3), "cm3": ("volume", 1e3),
    # rate, base mm/min
    "mm/min": ("rate", 1.0), "mm/s": ("rate", 60.0), "in/min": ("rate", 25.4),
    # angle, base degrees
    "deg": ("angle", 1.0),
    # dimensionless (status words, flags, counts)
    "1": ("none", 1.0),
}

BASE_UNIT = {"length": "mm", "force": "kN", "pressure": "kPa", "volume": "mm3",
             "rate": "mm/min", "angle": "deg", "none": "1"}


def known_units() -> tuple[str, ...]:
    """Every unit a profile or map may name."""
    return tuple(sorted(_UNITS))


def quantity(unit: str) -> str:
    """The physical quantity a unit measures; ``ValueError`` for an unknown unit."""
    try:
        return _UNITS[unit][0]
    except KeyError:
        known = ", ".join(sorted(_UNITS))
        raise ValueError(f"unknown unit {unit!r} (known: {known})") from None


def check_unit(unit: str, expected_quantity: str) -> None:
    got = quantity(unit)
    if got != expected_quantity:
        raise ValueError(f"unit {unit!r} is a {got}, expected a {expected_quantity} "
                         f"(e.g. {BASE_UNIT[expected_quantity]!r})")


def to_base(value: float, unit: str) -> float:
    return value * _UNITS[unit][1]


def from_base(value: float, unit: str) -> float:
    return value / _UNITS[unit][1]
