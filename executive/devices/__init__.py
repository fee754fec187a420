"""Device interfaces (what the executive commands) and their real drivers.

The interfaces are Protocols so that the digital twin (``sim``), the ROS 2 bridge and the fakes
in :mod:`executive.testing` implement them without inheriting from us.
"""

from executive.devices.interfaces import (
    Arm,
    ArmStatus,
    EnergyMode,
    EnergyState,
    EnergyUnit,
    Jaw,
    OperatingState,
    Stamped,
)

__all__ = [
    "Arm",
    "ArmStatus",
    "EnergyMode",
    "EnergyState",
    "EnergyUnit",
    "Jaw",
    "OperatingState",
    "Stamped",
]
