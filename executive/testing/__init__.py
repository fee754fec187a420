"""Test kit for users' own skills: fake devices, scripted perception, a manual clock.

Import it from tests only; nothing on the production path imports :mod:`executive.testing`
(STYLE §8). Everything here takes the injected clock, so a test advances a
:class:`ManualClock` instead of sleeping::

    clock = ManualClock()
    arm = FakeArm(clock, "PSM1", "pch")
    perception = ScriptedPerception(clock, [make_scene(0.0, shape="curved")])
    clock.advance(0.1)
    assert perception.latest() is not None
"""

from executive.clock import ManualClock
from executive.testing.fakes import (
    DEFAULT_ARM_POSE,
    FBF_JAW_LIMITS,
    ArmCommand,
    EnergyEdge,
    FakeArm,
    FakeDeviceError,
    FakeEnergyUnit,
    FakeJaw,
    JawCommand,
)
from executive.testing.harness import Rig, TickLimitReached, tick_until
from executive.testing.scenes import (
    FakeCamera,
    ScriptedPerception,
    default_calibration,
    empty_scene,
    make_scene,
    nan_cloud_scene,
    stale_scene,
)

__all__ = [
    "DEFAULT_ARM_POSE",
    "FBF_JAW_LIMITS",
    "ArmCommand",
    "EnergyEdge",
    "FakeArm",
    "FakeCamera",
    "FakeDeviceError",
    "FakeEnergyUnit",
    "FakeJaw",
    "JawCommand",
    "ManualClock",
    "Rig",
    "ScriptedPerception",
    "TickLimitReached",
    "default_calibration",
    "empty_scene",
    "make_scene",
    "nan_cloud_scene",
    "stale_scene",
    "tick_until",
]
