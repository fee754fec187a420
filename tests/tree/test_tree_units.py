"""Quantities in tree files: SI numbers or unit strings, and back to readable text."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import BaseModel

from executive.tree.units import (
    DISPLAY_UNIT,
    UNITS,
    Duration,
    Length,
    UnitError,
    dimension_of,
    format_quantity,
    parse_quantity,
)


@given(
    st.sampled_from(sorted(UNITS)).flatmap(
        lambda dim: st.tuples(st.just(dim), st.sampled_from(sorted(UNITS[dim])))
    ),
    st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False),
)
def test_parse_of_a_number_with_a_unit_scales_by_the_unit(
    dim_unit: tuple[str, str], number: float
) -> None:
    dimension, unit = dim_unit
    text = f"{number!r} {unit}"
    assert parse_quantity(text, dimension) == pytest.approx(
        number * UNITS[dimension][unit], rel=1e-12, abs=1e-300
    )


@given(
    st.sampled_from(sorted(DISPLAY_UNIT)),
    st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False),
)
def test_formatted_quantity_parses_back_to_the_value_at_its_precision(
    dimension: str, shown: float
) -> None:
    unit = DISPLAY_UNIT[dimension]
    si = shown * UNITS[dimension][unit]
    text = format_quantity(si, dimension, digits=3)
    assert text.endswith(f" {unit}")
    back = parse_quantity(text, dimension)
    assert back == pytest.approx(si, abs=0.6e-3 * UNITS[dimension][unit])


def test_format_quantity_drops_trailing_zeros() -> None:
    assert format_quantity(0.003, "length") == "3 mm"
    assert format_quantity(0.0015, "length") == "1.5 mm"
    assert format_quantity(math.pi / 6, "angle") == "30 deg"
    assert format_quantity(0.0, "speed") == "0 mm/s"
    assert format_quantity(-1e-9, "length") == "0 mm"


def test_a_unit_of_another_dimension_names_the_accepted_ones() -> None:
    with pytest.raises(UnitError, match="'s' is a unit of duration, not length; use one of: m"):
        parse_quantity("2 s", "length")


@pytest.mark.parametrize("bad", [True, "abc", "1 parsec", float("inf"), "nan", [1]])
def test_non_quantities_are_refused(bad: object) -> None:
    with pytest.raises(UnitError):
        parse_quantity(bad, "length")


def test_dimension_marker_is_visible_on_the_field() -> None:
    class Params(BaseModel):
        offset: Length
        wait: Duration
        label: str

    fields = Params.model_fields
    assert dimension_of(fields["offset"]) == "length"
    assert dimension_of(fields["wait"]) == "duration"
    assert dimension_of(fields["label"]) is None
    assert Params(offset="3 mm", wait="300 ms", label="x").offset == pytest.approx(0.003)
