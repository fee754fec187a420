"""Hardware interfaces, following CRTK names and semantics.

An :class:`Arm` is what a dVRK PSM offers through CRTK (``measured_cp``, ``setpoint_cp``,
``servo_cp``, ``move_cp``, ``measured_js``, ``measured_cf``, ``jaw``, ``operating_state``), in
the arm's own base frame. Every query returns its value with the timestamp of the measurement,
so freshness can be checked rather than assumed. ``servo_cp`` is an unchecked direct goal on
the dVRK: the executive's :class:`executive.motion.ArmDriver` converts camera-frame targets,
clamps each step and refuses out-of-envelope targets before anything reaches an Arm.

An :class:`EnergyUnit` is the electrosurgical unit behind its switch (the Arduino). Nothing but
:class:`executive.energy.EnergyController` may call ``on``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt

from executive.geometry import Pose

T = TypeVar("T")
T_co = TypeVar("T_co", covariant=True)


@dataclass(frozen=True)
class Stamped(Generic[T]):
    """A value with the time it was measured (or commanded), seconds on the system clock."""

    value: T
    stamp: float


class OperatingState(str, enum.Enum):
    """CRTK operating states."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


@dataclass(frozen=True)
class Wrench:
    """A Cartesian wrench (CRTK ``measured_cf``): force (N) and torque (N·m), each a 3-vector,
    in the frame of whoever returns it (an :class:`Arm`: its base frame)."""

    force: npt.NDArray[np.float64]
    torque: npt.NDArray[np.float64]

    @classmethod
    def zero(cls) -> Wrench:
        return cls(np.zeros(3), np.zeros(3))

    def rotated(self, rotation: npt.NDArray[np.float64]) -> Wrench:
        """The same wrench about the same point, expressed in a frame rotated by ``rotation``
        (the matrix taking this frame's coordinates into the new one's)."""
        return Wrench(np.asarray(rotation @ self.force, dtype=np.float64),
                      np.asarray(rotation @ self.torque, dtype=np.float64))


@dataclass(frozen=True)
class ArmStatus:
    """CRTK ``operating_state`` plus the flags readiness needs (DESIGN §8.1)."""

    state: OperatingState
    is_homed: bool
    is_busy: bool = False


@runtime_checkable
class Jaw(Protocol):
    """The jaw of a PSM tool (CRTK ``jaw/…``), angles in radians."""

    @property
    def limits(self) -> tuple[float, float]:
        """(min, max) jaw angle the tool allows, radians."""
        ...

    def measured_jp(self) -> Stamped[float]:
        """Measured jaw angle."""
        ...

    def measured_jf(self) -> Stamped[float]:
        """Measured jaw effort (N·m); a closed jaw holding tissue shows effort."""
        ...

    def setpoint_jp(self) -> Stamped[float]:
        ...

    def servo_jp(self, angle: float) -> float:
        """Direct jaw goal; returns the angle actually sent."""
        ...

    def move_jp(self, angle: float) -> float:
        """Interpolated jaw goal; returns the angle actually sent."""
        ...


@runtime_checkable
class Arm(Protocol):
    """A patient-side manipulator, in its base frame, CRTK semantics."""

    @property
    def name(self) -> str:
        """Configured name, e.g. ``PSM1``."""
        ...

    @property
    def tool(self) -> str:
        """Mounted tool, e.g. ``pch`` or ``fbf``."""
        ...

    @property
    def jaw(self) -> Jaw:
        ...

    def operating_state(self) -> Stamped[ArmStatus]:
        ...

    def measured_cp(self) -> Stamped[Pose]:
        """Measured tool-tip pose in the base frame (as the kinematics report it)."""
        ...

    def setpoint_cp(self) -> Stamped[Pose]:
        """Last commanded tool-tip pose in the base frame."""
        ...

    def measured_js(self) -> Stamped[npt.NDArray[np.float64]]:
        """Measured joint positions."""
        ...

    def measured_cf(self) -> Stamped[Wrench]:
        """The wrench the environment exerts on the tool tip, base frame (CRTK
        ``spatial/measured_cf``). A dVRK PSM has no force sensor: it estimates this from its
        joint efforts, with an offset that drifts with the pose, so compare readings taken
        during one short motion rather than one reading against zero."""
        ...

    def servo_cp(self, goal: Pose) -> Pose:
        """Direct Cartesian goal for this control period; returns the goal actually sent."""
        ...

    def move_cp(self, goal: Pose) -> Pose:
        """Interpolated Cartesian goal (joint-space interpolation: never used for a cut)."""
        ...

    def hold(self) -> None:
        """Stop moving and hold the current pose."""
        ...


class EnergyMode(str, enum.Enum):
    """Monopolar modes of the electrosurgical unit."""

    CUT = "cut"
    COAG = "coag"


@dataclass(frozen=True)
class EnergyState:
    """What the energy unit reports."""

    on: bool
    mode: EnergyMode | None
    pedal_pressed: bool = False  # the surgeon's own monopolar pedal (DESIGN §8.10)
    fault: str | None = None


@runtime_checkable
class EnergyUnit(Protocol):
    """The ESU behind its switch. Only the EnergyController calls these."""

    def on(self, mode: EnergyMode) -> None:
        """Start delivering energy in ``mode``."""
        ...

    def off(self) -> None:
        """Stop delivering energy. Must be safe to call at any time, repeatedly."""
        ...

    def keep_alive(self) -> None:
        """Refresh the unit's watchdog; without it the unit turns itself off (DESIGN §8.9)."""
        ...

    def state(self) -> Stamped[EnergyState]:
        ...
