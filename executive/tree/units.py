"""Quantities with units in tree files and configs.

Parameters accept either a bare number, taken as SI (metres, seconds, radians), or a string of a
number and a unit: ``"0.5 mm"``, ``"1 cm"``, ``"2 s"``, ``"300 ms"``, ``"30 deg"``, ``"5 mm/s"``.
Everything is converted to SI on load, so code never sees a unit. A unit of the wrong dimension
(``"2 s"`` for a length) is an error that names the units that would have been accepted.

The annotated types (:data:`Length`, :data:`Duration`, …) are what a skill's ``Params`` model
uses; they also give ``surgex schema`` a JSON Schema that accepts both spellings.

A tiny table beats a units library here: we need five dimensions, exact factors and error
messages in the language of a tree author.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any

from pydantic import BeforeValidator, WithJsonSchema

#: Unit factors to SI, per dimension.
UNITS: Mapping[str, Mapping[str, float]] = {
    "length": {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "µm": 1e-6},
    "duration": {"s": 1.0, "ms": 1e-3, "min": 60.0},
    "angle": {"rad": 1.0, "deg": math.pi / 180.0, "°": math.pi / 180.0},
    "speed": {"m/s": 1.0, "cm/s": 1e-2, "mm/s": 1e-3},
    "angular_speed": {"rad/s": 1.0, "deg/s": math.pi / 180.0},
    "frequency": {"Hz": 1.0, "kHz": 1e3},
}

SI_UNIT = {
    "length": "m",
    "duration": "s",
    "angle": "rad",
    "speed": "m/s",
    "angular_speed": "rad/s",
    "frequency": "Hz",
}

_QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([^\d\s].*?)?\s*$")


class UnitError(ValueError):
    """A value that is not a quantity of the expected dimension."""


def parse_quantity(value: Any, dimension: str) -> float:
    """Convert ``value`` to SI for ``dimension``.

    Raises:
        UnitError: for a wrong type, an unknown unit, a unit of another dimension, or a value
            that is not finite.
    """
    table = UNITS[dimension]
    if isinstance(value, bool):  # bool is an int subclass; `true` is never a length
        raise UnitError(f"expected a {dimension}, got a boolean")
    if isinstance(value, int | float):
        number = float(value)
    elif isinstance(value, str):
        match = _QUANTITY.match(value)
        if match is None:
            raise UnitError(
                f"expected a {dimension} such as '{_example(dimension)}', got {value!r}"
            )
        number = float(match.group(1))
        unit = match.group(2)
        if unit is None:
            pass  # a bare number in a string is SI too
        elif unit in table:
            number *= table[unit]
        else:
            other = [dim for dim, units in UNITS.items() if unit in units]
            accepted = ", ".join(table)
            if other:
                raise UnitError(
                    f"'{unit}' is a unit of {other[0].replace('_', ' ')}, "
                    f"not {dimension.replace('_', ' ')}; use one of: {accepted}"
                )
            raise UnitError(f"unknown unit '{unit}' for a {dimension}; use one of: {accepted}")
    else:
        raise UnitError(f"expected a {dimension}, got {type(value).__name__}")
    if not math.isfinite(number):
        raise UnitError(f"a {dimension} must be finite, got {value!r}")
    return number


def _example(dimension: str) -> str:
    return {
        "length": "0.5 mm",
        "duration": "2 s",
        "angle": "30 deg",
        "speed": "5 mm/s",
        "angular_speed": "10 deg/s",
        "frequency": "10 Hz",
    }[dimension]


def _schema(dimension: str) -> dict[str, Any]:
    units = "|".join(re.escape(u) for u in UNITS[dimension])
    number = r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?"
    return {
        "anyOf": [
            {"type": "number"},
            {"type": "string", "pattern": rf"^\s*{number}\s*({units})?\s*$"},
        ],
        "description": f"{dimension.replace('_', ' ')}: a number in {SI_UNIT[dimension]} "
        f"or a string such as '{_example(dimension)}'",
    }


def _si(dimension: str) -> BeforeValidator:
    return BeforeValidator(lambda v: parse_quantity(v, dimension))


@dataclass(frozen=True)
class Dimension:
    """Marks a field as a quantity, so renderers and schema tools can find its dimension.

    Pydantic ignores metadata it does not know, so the marker costs nothing at validation.
    """

    name: str


def dimension_of(metadata: Any) -> str | None:
    """The dimension of a pydantic field (its ``FieldInfo`` or metadata list), if a quantity."""
    items = getattr(metadata, "metadata", metadata)
    for item in items or ():
        if isinstance(item, Dimension):
            return item.name
    return None


# Spelled out one by one (not built by a factory) so that type checkers see plain aliases.
Length = Annotated[
    float, _si("length"), WithJsonSchema(_schema("length")), Dimension("length")
]
Duration = Annotated[
    float, _si("duration"), WithJsonSchema(_schema("duration")), Dimension("duration")
]
Angle = Annotated[float, _si("angle"), WithJsonSchema(_schema("angle")), Dimension("angle")]
Speed = Annotated[float, _si("speed"), WithJsonSchema(_schema("speed")), Dimension("speed")]
AngularSpeed = Annotated[
    float,
    _si("angular_speed"),
    WithJsonSchema(_schema("angular_speed")),
    Dimension("angular_speed"),
]
Frequency = Annotated[
    float, _si("frequency"), WithJsonSchema(_schema("frequency")), Dimension("frequency")
]


def format_mm(metres: float, digits: int = 2) -> str:
    """Reports print millimetres, as the paper does."""
    return f"{metres * 1e3:.{digits}f} mm"


#: The unit each dimension is shown in to a person: millimetres and degrees, as the paper.
DISPLAY_UNIT = {
    "length": "mm",
    "duration": "s",
    "angle": "deg",
    "speed": "mm/s",
    "angular_speed": "deg/s",
    "frequency": "Hz",
}


def format_quantity(si_value: float, dimension: str, digits: int = 2) -> str:
    """An SI value in the unit a reader expects (``0.003`` length -> ``'3 mm'``).

    Trailing zeros are dropped so that what is printed reads like what was written in YAML,
    and the string parses back with :func:`parse_quantity`.
    """
    unit = DISPLAY_UNIT[dimension]
    shown = si_value / UNITS[dimension][unit]
    text = f"{shown:.{digits}f}".rstrip("0").rstrip(".")
    if text in ("-0", ""):
        text = "0"
    return f"{text} {unit}"
