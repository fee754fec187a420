"""Reading a jaw, and deciding from its angle and effort whether it holds tissue.

The arm driver offers jaw *commands* (``jaw_servo``, limit-checked) but no jaw query, so the
skills read the arm's CRTK jaw (``measured_jp``, ``measured_jf``) through the handle's driver,
read-only, and check the reading's age like a kinematic measurement (DESIGN §8.2).

What a hold looks like (docs/sim.md, ``executive.testing.FakeJaw``): jaws closing on tissue stop
at the tissue's thickness (the twin: at the 20° hold angle) and/or show squeeze effort; with
nothing between them they close fully and show no effort. A slipped grasp and a tear look the
same from the jaw: fully closed, no effort.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class JawReading:
    angle: float  # radians
    effort: float  # N·m
    stamp: float  # seconds, run clock

    def describe(self) -> str:
        return f"jaw {math.degrees(self.angle):.1f}°, effort {self.effort:.3f} N·m"


def read_jaw(handle: Any) -> JawReading:
    """The jaw's measured angle and effort (read-only; nothing is commanded)."""
    return read_driver_jaw(handle.driver)


def read_driver_jaw(driver: Any) -> JawReading:
    """:func:`read_jaw` from an arm driver (conditions see drivers, not skill handles)."""
    jaw = driver.arm.jaw
    angle = jaw.measured_jp()
    effort = jaw.measured_jf()
    return JawReading(float(angle.value), float(effort.value), float(angle.stamp))


def jaw_age_problem(reading: JawReading, now: float, max_age: float) -> str | None:
    age = now - reading.stamp
    if age > max_age:
        return f"jaw measurements are {age * 1e3:.0f} ms old (limit {max_age * 1e3:.0f} ms)"
    return None


def holds_tissue(
    reading: JawReading, close_angle: float, min_gap: float, min_effort: float
) -> bool:
    """Tissue between the jaws: stopped ``min_gap`` short of the commanded close angle, or
    squeezing with at least ``min_effort``."""
    return reading.angle >= close_angle + min_gap or reading.effort >= min_effort


def grasp_lost(reading: JawReading, closed_below: float, min_effort: float) -> bool:
    """A grasp that slipped or tore: the jaws closed fully and no effort shows."""
    return reading.angle <= closed_below and reading.effort < min_effort
