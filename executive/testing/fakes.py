"""Fake devices: an arm, its jaw and an energy unit that record everything they are told.

Each fake implements the Protocol of :mod:`executive.devices.interfaces`, takes the injected
clock (so every stamp is a clock time and a test never sleeps), keeps a list of every command it
received, and can be told to misbehave the way real hardware does: fault, freeze, disable,
disconnect, keep a kinematic bias. They are deliberately simple — a goal is reached at the next
measurement, or with a first-order lag — because they test the executive's logic, not dynamics;
the digital twin in ``sim`` is the place for physics.

Fakes raise on what real hardware would never accept from a correct executive (a jaw angle past
its mechanical limits), so a skill that bypasses the driver fails its test loudly.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from executive.clock import Clock
from executive.devices.interfaces import (
    ArmStatus,
    EnergyMode,
    EnergyState,
    OperatingState,
    Stamped,
    Wrench,
)
from executive.geometry import Pose

#: Fenestrated Bipolar Forceps jaw limits (DESIGN §8.12), radians.
FBF_JAW_LIMITS = (math.radians(-40.0), math.radians(80.0))


class FakeDeviceError(ConnectionError):
    """What a fake raises when told to fail (a lost serial link, a dropped ROS connection)."""


# --------------------------------------------------------------------------------------------
# Jaw
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JawCommand:
    t: float
    kind: str  # "servo_jp" or "move_jp"
    angle: float
    accepted: bool  # False while the arm was not enabled: the command had no effect


class FakeJaw:
    """A PSM tool's jaw. Closed on tissue (``holding_tissue``) it shows effort in ``measured_jf``.

    Args:
        clock: stamps.
        limits: (min, max) radians; commands outside raise ``ValueError``.
        angle: initial angle.
        closed_below: an angle at or below this counts as closed.
        holding_effort: the effort (N·m) a closed jaw on tissue reports.
    """

    def __init__(
        self,
        clock: Clock,
        limits: tuple[float, float] = FBF_JAW_LIMITS,
        angle: float = 0.0,
        *,
        closed_below: float = math.radians(5.0),
        holding_effort: float = 0.4,
    ) -> None:
        self._clock = clock
        self._limits = (float(limits[0]), float(limits[1]))
        self._angle = float(angle)
        self._setpoint = float(angle)
        self._setpoint_stamp = clock.now()
        self.closed_below = closed_below
        self.holding_effort = holding_effort
        #: Tissue between the jaws: a closed jaw then reports ``holding_effort``.
        self.holding_tissue = False
        #: Commands take effect only while True (the arm toggles it when it is not enabled).
        self.accepting = True
        #: Stamp of the frozen measurement while frozen (the arm's :meth:`FakeArm.freeze`).
        self.frozen_at: float | None = None
        self.commands: list[JawCommand] = []
        self._lock = threading.Lock()

    @property
    def limits(self) -> tuple[float, float]:
        return self._limits

    @property
    def angle(self) -> float:
        return self._angle

    @property
    def is_closed(self) -> bool:
        return self._angle <= self.closed_below

    def measured_jp(self) -> Stamped[float]:
        return Stamped(self._angle, self._stamp())

    def measured_jf(self) -> Stamped[float]:
        effort = self.holding_effort if (self.holding_tissue and self.is_closed) else 0.0
        return Stamped(effort, self._stamp())

    def setpoint_jp(self) -> Stamped[float]:
        return Stamped(self._setpoint, self._setpoint_stamp)

    def servo_jp(self, angle: float) -> float:
        return self._command("servo_jp", angle)

    def move_jp(self, angle: float) -> float:
        return self._command("move_jp", angle)

    def _command(self, kind: str, angle: float) -> float:
        low, high = self._limits
        if not (math.isfinite(angle) and low <= angle <= high):
            raise ValueError(
                f"jaw angle {angle} rad is outside the tool's limits {self._limits}: the driver "
                "should have refused it"
            )
        with self._lock:
            now = self._clock.now()
            self.commands.append(JawCommand(now, kind, float(angle), self.accepting))
            if self.accepting:
                self._setpoint = float(angle)
                self._setpoint_stamp = now
                self._angle = float(angle)
        return float(angle)

    def _stamp(self) -> float:
        return self._clock.now() if self.frozen_at is None else self.frozen_at


# --------------------------------------------------------------------------------------------
# Arm
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmCommand:
    """One command a :class:`FakeArm` received, base frame."""

    t: float
    kind: str  # "servo_cp", "move_cp" or "hold"
    goal: Pose | None  # None for hold
    accepted: bool  # False while not ENABLED: the arm did not move


#: A plausible PSM tool-tip pose in its base frame (about 12 cm below the remote centre).
DEFAULT_ARM_POSE = Pose.from_translation([0.0, 0.0, -0.12])


class FakeArm:
    """A PSM with CRTK semantics and a trivial kinematic response.

    * ``servo_cp``/``move_cp`` set the setpoint; without ``lag`` the tool is there at the next
      measurement, with ``lag`` (a time constant, seconds) it approaches the setpoint as a
      first-order system on the injected clock.
    * ``bias`` models a kinematic error as on a real arm: commands and measurements live in the
      same (kinematic) frame — the arm servos its kinematic pose to the goal and
      ``measured_cp`` reports it — while the tool really is at ``bias⁻¹ ∘ measured``
      (:meth:`true_cp`, what vision sees). So ``measured = bias ∘ true`` always holds, and a
      goal commanded from raw kinematics is missed by the bias.
    * Fault injection: :meth:`fault` (FAULT, stops moving), :meth:`disable` (DISABLED),
      :meth:`freeze` (measurements stop updating — pose and stamp — as when the CRTK stream
      stalls). Commands received while not ENABLED are recorded with ``accepted=False`` and
      change nothing, as on the dVRK.
    * ``load`` is the environment: given the tool's true pose it returns the wrench on the tip
      (base frame) that ``measured_cf`` reports, e.g. a spring to an anchor for tissue that is
      held, a constant for tissue that slides; without it ``measured_cf`` reads zero.

    Args:
        clock: stamps and lag integration.
        name, tool: CRTK name and mounted tool.
        pose: initial tool-tip pose, base frame.
        jaw: the tool's jaw (a default :class:`FakeJaw` if omitted).
        lag: first-order time constant, seconds; ``None``: goals are reached at once.
        bias: kinematic bias applied to ``measured_cp``.
        homed: readiness flag.
        joints: measured joint positions to report.
        load: the wrench the environment exerts at a true tool pose (``measured_cf``).
    """

    def __init__(
        self,
        clock: Clock,
        name: str = "PSM1",
        tool: str = "pch",
        *,
        pose: Pose = DEFAULT_ARM_POSE,
        jaw: FakeJaw | None = None,
        lag: float | None = None,
        bias: Pose | None = None,
        homed: bool = True,
        joints: npt.ArrayLike = (0.0, 0.0, 0.12, 0.0, 0.0, 0.0),
        load: Callable[[Pose], Wrench] | None = None,
    ) -> None:
        if lag is not None and lag <= 0:
            raise ValueError(f"lag is a time constant and must be > 0, got {lag}")
        self._clock = clock
        self._name = name
        self._tool = tool
        self._jaw = jaw if jaw is not None else FakeJaw(clock)
        self._lock = threading.Lock()
        self._kinematic = pose
        self._setpoint = pose
        self._setpoint_stamp = clock.now()
        self._last_update = clock.now()
        self._state = OperatingState.ENABLED
        self._state_stamp = clock.now()
        self._homed = homed
        self._frozen: tuple[Pose, float] | None = None
        self._joints = np.asarray(joints, dtype=np.float64)
        self.lag = lag
        self.bias = bias if bias is not None else Pose.identity()
        self.load = load
        self.commands: list[ArmCommand] = []

    # ---------------------------------------------------------------- Arm protocol

    @property
    def name(self) -> str:
        return self._name

    @property
    def tool(self) -> str:
        return self._tool

    @property
    def jaw(self) -> FakeJaw:
        return self._jaw

    def operating_state(self) -> Stamped[ArmStatus]:
        with self._lock:
            return Stamped(ArmStatus(self._state, self._homed), self._state_stamp)

    def measured_cp(self) -> Stamped[Pose]:
        with self._lock:
            if self._frozen is not None:
                pose, stamp = self._frozen
                return Stamped(pose, stamp)
            self._advance()
            return Stamped(self._kinematic, self._clock.now())

    def setpoint_cp(self) -> Stamped[Pose]:
        with self._lock:
            return Stamped(self._setpoint, self._setpoint_stamp)

    def measured_js(self) -> Stamped[npt.NDArray[np.float64]]:
        with self._lock:
            stamp = self._frozen[1] if self._frozen is not None else self._clock.now()
            return Stamped(self._joints.copy(), stamp)

    def measured_cf(self) -> Stamped[Wrench]:
        with self._lock:
            if self._frozen is not None:
                pose, stamp = self._frozen
            else:
                self._advance()
                pose, stamp = self._kinematic, self._clock.now()
        wrench = Wrench.zero() if self.load is None else self.load(self.bias.inverse() @ pose)
        return Stamped(wrench, stamp)

    def servo_cp(self, goal: Pose) -> Pose:
        return self._command("servo_cp", goal)

    def move_cp(self, goal: Pose) -> Pose:
        return self._command("move_cp", goal)

    def hold(self) -> None:
        with self._lock:
            self._advance()
            accepted = self._state is OperatingState.ENABLED
            self.commands.append(ArmCommand(self._clock.now(), "hold", None, accepted))
            if accepted:
                self._setpoint = self._kinematic
                self._setpoint_stamp = self._clock.now()

    # ---------------------------------------------------------------- test controls

    def true_cp(self) -> Pose:
        """Where the tool really is (no bias), base frame."""
        with self._lock:
            self._advance()
            return self.bias.inverse() @ self._kinematic

    @property
    def servo_goals(self) -> list[Pose]:
        """The goals of every accepted ``servo_cp``, in order."""
        return [c.goal for c in self.commands if c.kind == "servo_cp" and c.goal and c.accepted]

    def fault(self) -> None:
        """Drop to FAULT: the arm stops where it is and ignores commands."""
        self._set_state(OperatingState.FAULT)

    def disable(self) -> None:
        self._set_state(OperatingState.DISABLED)

    def enable(self) -> None:
        """Back to ENABLED (also clears a FAULT, as a dVRK reset does)."""
        self._set_state(OperatingState.ENABLED)

    def set_homed(self, homed: bool) -> None:
        with self._lock:
            self._homed = homed
            self._state_stamp = self._clock.now()

    def freeze(self) -> None:
        """Measurements stop updating (pose and stamp), as when the CRTK stream stalls."""
        with self._lock:
            self._advance()
            self._frozen = (self._kinematic, self._clock.now())
            self._jaw.frozen_at = self._clock.now()

    def unfreeze(self) -> None:
        with self._lock:
            self._frozen = None
            self._jaw.frozen_at = None

    # ---------------------------------------------------------------- internals

    def _command(self, kind: str, goal: Pose) -> Pose:
        with self._lock:
            self._advance()
            now = self._clock.now()
            accepted = self._state is OperatingState.ENABLED
            self.commands.append(ArmCommand(now, kind, goal, accepted))
            if accepted:
                self._setpoint = goal
                self._setpoint_stamp = now
                if self.lag is None:
                    self._kinematic = goal
            return goal

    def _set_state(self, state: OperatingState) -> None:
        with self._lock:
            self._advance()
            self._state = state
            self._state_stamp = self._clock.now()
            self._jaw.accepting = state is OperatingState.ENABLED
            if state is not OperatingState.ENABLED:
                self._setpoint = self._kinematic  # a stopped arm holds where it is

    def _advance(self) -> None:
        """Integrate the first-order lag up to now (lock held)."""
        now = self._clock.now()
        dt = now - self._last_update
        self._last_update = now
        if self._state is not OperatingState.ENABLED or self.lag is None or dt <= 0:
            return
        alpha = 1.0 - math.exp(-dt / self.lag)
        here, goal = self._kinematic, self._setpoint
        position = here.position + alpha * (goal.position - here.position)
        rotvec = Rotation.from_matrix(here.rotation.T @ goal.rotation).as_rotvec()
        rotation = here.rotation @ Rotation.from_rotvec(alpha * rotvec).as_matrix()
        self._kinematic = Pose(position, rotation)


# --------------------------------------------------------------------------------------------
# Energy unit
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EnergyEdge:
    """A change of the unit's output: on (with its mode) or off, at clock time ``t``."""

    t: float
    on: bool
    mode: EnergyMode | None
    cause: str  # "command" or "watchdog"


class FakeEnergyUnit:
    """An ESU behind its switch, recording every call and every edge.

    Args:
        clock: stamps.
        watchdog: if set, the unit turns itself off once this long passes without a refresh
            (``on`` or ``keep_alive``), as the firmware does (DESIGN §8.9). The off edge is
            stamped at the moment the watchdog expired, found lazily on the next call or
            :meth:`poll`.

    Attributes:
        pedal_pressed: the surgeon's own pedal (settable).
        fault: a fault string the unit reports (settable).
        calls: every call, ``(t, name, mode)``, including failed ones.
        edges: every output change, in order.
        keep_alives: clock times of the keep-alives received.
    """

    def __init__(self, clock: Clock, *, watchdog: float | None = None) -> None:
        if watchdog is not None and watchdog <= 0:
            raise ValueError(f"watchdog must be > 0 s, got {watchdog}")
        self._clock = clock
        self._lock = threading.Lock()
        self.watchdog = watchdog
        self.pedal_pressed = False
        self.fault: str | None = None
        self.calls: list[tuple[float, str, EnergyMode | None]] = []
        self.edges: list[EnergyEdge] = []
        self.keep_alives: list[float] = []
        self._on = False
        self._mode: EnergyMode | None = None
        self._refreshed = 0.0
        self._fail_next: BaseException | None = None
        self._disconnected = False

    # ---------------------------------------------------------------- EnergyUnit protocol

    def on(self, mode: EnergyMode) -> None:
        with self._lock:
            self._enter("on", EnergyMode(mode))
            if not self._on or self._mode != mode:
                self.edges.append(EnergyEdge(self._clock.now(), True, EnergyMode(mode), "command"))
            self._on = True
            self._mode = EnergyMode(mode)
            self._refreshed = self._clock.now()

    def off(self) -> None:
        with self._lock:
            self._enter("off", None)
            if self._on:
                self.edges.append(EnergyEdge(self._clock.now(), False, None, "command"))
            self._on = False
            self._mode = None

    def keep_alive(self) -> None:
        with self._lock:
            self._enter("keep_alive", None)
            self.keep_alives.append(self._clock.now())
            self._refreshed = self._clock.now()

    def state(self) -> Stamped[EnergyState]:
        with self._lock:
            self._enter("state", None)
            return Stamped(
                EnergyState(self._on, self._mode, self.pedal_pressed, self.fault),
                self._clock.now(),
            )

    # ---------------------------------------------------------------- test controls

    @property
    def is_on(self) -> bool:
        with self._lock:
            self._apply_watchdog()
            return self._on

    @property
    def mode(self) -> EnergyMode | None:
        with self._lock:
            self._apply_watchdog()
            return self._mode

    def poll(self) -> bool:
        """Let the watchdog act at the current clock time; returns whether energy is on."""
        return self.is_on

    def raise_on_next_call(self, exc: BaseException | None = None) -> None:
        """The next call (any of them) raises ``exc`` and has no effect, like a lost link."""
        with self._lock:
            self._fail_next = exc if exc is not None else FakeDeviceError("energy unit: link lost")

    def disconnect(self) -> None:
        """Every call raises :class:`FakeDeviceError` until :meth:`reconnect`."""
        with self._lock:
            self._disconnected = True

    def reconnect(self) -> None:
        with self._lock:
            self._disconnected = False

    def on_intervals(self) -> list[tuple[float, float | None, EnergyMode]]:
        """(start, end, mode) of every stretch of output; ``end`` is None while still on."""
        with self._lock:
            self._apply_watchdog()
            intervals: list[tuple[float, float | None, EnergyMode]] = []
            start: float | None = None
            mode: EnergyMode | None = None
            for edge in self.edges:
                if edge.on:
                    if start is not None and mode is not None:  # a mode change
                        intervals.append((start, edge.t, mode))
                    start, mode = edge.t, edge.mode
                elif start is not None and mode is not None:
                    intervals.append((start, edge.t, mode))
                    start, mode = None, None
            if start is not None and mode is not None:
                intervals.append((start, None, mode))
            return intervals

    def on_time(self) -> float:
        """Total seconds of output so far (an open interval counts up to now)."""
        now = self._clock.now()
        return sum((now if end is None else end) - start for start, end, _ in self.on_intervals())

    # ---------------------------------------------------------------- internals (lock held)

    def _enter(self, name: str, mode: EnergyMode | None) -> None:
        self.calls.append((self._clock.now(), name, mode))
        self._apply_watchdog()
        if self._disconnected:
            raise FakeDeviceError(f"energy unit: disconnected ({name})")
        if self._fail_next is not None:
            exc, self._fail_next = self._fail_next, None
            raise exc

    def _apply_watchdog(self) -> None:
        if self.watchdog is None or not self._on:
            return
        expiry = self._refreshed + self.watchdog
        if self._clock.now() >= expiry:
            self.edges.append(EnergyEdge(expiry, False, None, "watchdog"))
            self._on = False
            self._mode = None
