"""The executive's only way to move an arm: camera-frame targets, clamped servo steps.

DESIGN §3, §4 and §8.1–8.4, §8.12. Skills compute targets in the camera frame (``ecm_left``),
where perception measures everything; an :class:`ArmDriver` converts them into the arm's base
frame with the arm's registration ``T_base_camera`` and sends **small servo steps**, one per
tick, never a blocking move. On the dVRK ``servo_cp`` is an unchecked direct goal, so every
limit lives here:

* a goal outside the workspace envelope (camera frame) is **refused** with
  :class:`~executive.errors.TargetRefused` and nothing reaches the arm — never clamped into
  the box, because a target outside the view means perception or the skill is wrong;
* a goal inside the envelope is approached by at most ``min(max_step, speed·dt)`` per command
  and ``max_angular_step`` of rotation. That is ordinary motion limiting, not a refusal: the
  driver returns the pose it actually sent and says whether the step was clamped
  (:attr:`ArmDriver.last_command`);
* jaw angles outside the tool's limits are refused (§8.12);
* no motion unless the arm is ready (enabled, homed, no fault, expected tool — §8.1) and its
  kinematics are fresh (§8.2), because a step cap computed from a stale pose caps nothing.

Steps start from the arm's *setpoint* (the last commanded pose), not its measurement: a servo
stream must be continuous in the setpoint, and stepping from a noisy measurement would feed the
kinematic noise straight into the commands. The per-step cap therefore bounds the commanded
velocity; tracking is the arm controller's job (the dVRK faults on a large tracking error).

Before every command the driver calls the runtime's command *gate* with ``(device, owner)``.
The gate raises :class:`~executive.errors.CommandInhibited` while motion is inhibited (paused,
aborted, faulted) and runs pending preemptions first, so an old branch is stopped before a new
one commands anything (DESIGN §6). :meth:`ArmDriver.safe_hold` is the one ungated path: a hold
is always safe, and the safe stop must reach the arm precisely when everything else is
inhibited.

The limit functions (:func:`limit_step`, :func:`in_envelope`) are pure and property-tested.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial.transform import Rotation

from executive.clock import Clock
from executive.devices.interfaces import Arm, OperatingState, Stamped, Wrench
from executive.errors import CommandInhibited, TargetRefused
from executive.events import EventSink
from executive.geometry import Pose
from executive.tree.units import Angle, Duration, Length, Speed

#: The runtime's command gate: ``gate(device, owner)`` returns or raises CommandInhibited.
Gate = Callable[[str, str], None]


def allow_all(device: str, owner: str) -> None:
    """The default gate: nothing is inhibited (unit tests and notebooks without a runtime)."""


# --------------------------------------------------------------------------------------------
# Pure limit functions
# --------------------------------------------------------------------------------------------


def in_envelope(
    point: npt.ArrayLike, min_xyz: Sequence[float], max_xyz: Sequence[float]
) -> bool:
    """True if ``point`` is finite and inside the closed axis-aligned box ``[min, max]``."""
    p = np.asarray(point, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        return False
    return bool(np.all(p >= np.asarray(min_xyz)) and np.all(p <= np.asarray(max_xyz)))


def limit_step(
    current: Pose, goal: Pose, max_step: float, max_angle: float = math.inf
) -> tuple[Pose, bool]:
    """One servo step from ``current`` toward ``goal``.

    The translation moves at most ``max_step`` metres along the straight line to the goal
    (direction preserved) and the rotation turns at most ``max_angle`` radians about the axis
    of the relative rotation. A goal within both caps is returned exactly.

    Returns:
        (the pose to send, whether either cap clamped the step).

    Raises:
        ValueError: a negative cap.
    """
    if max_step < 0 or max_angle < 0:
        raise ValueError(f"caps must be >= 0, got max_step={max_step}, max_angle={max_angle}")
    delta = goal.position - current.position
    distance = float(np.linalg.norm(delta))
    clamped = False
    position = goal.position
    if distance > max_step:
        position = current.position + delta * (max_step / distance)
        clamped = True
    rotation = goal.rotation
    rotvec = Rotation.from_matrix(current.rotation.T @ goal.rotation).as_rotvec()
    angle = float(np.linalg.norm(rotvec))
    if angle > max_angle:
        partial = Rotation.from_rotvec(rotvec * (max_angle / angle)).as_matrix()
        rotation = current.rotation @ partial
        clamped = True
    if not clamped:
        return goal, False
    return Pose(position, rotation), True


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


class WorkspaceEnvelope(BaseModel):
    """Axis-aligned box in the camera frame (``ecm_left``, z forward), metres.

    The defaults cover a dVRK endoscope's working view: ±60 mm across, 40–160 mm deep.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_xyz: tuple[Length, Length, Length] = (-0.06, -0.06, 0.04)
    max_xyz: tuple[Length, Length, Length] = (0.06, 0.06, 0.16)

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceEnvelope:
        if not all(lo < hi for lo, hi in zip(self.min_xyz, self.max_xyz, strict=True)):
            raise ValueError(
                f"workspace min_xyz {self.min_xyz} must be below max_xyz {self.max_xyz} on "
                "every axis"
            )
        return self

    def contains(self, point: npt.ArrayLike) -> bool:
        return in_envelope(point, self.min_xyz, self.max_xyz)


class MotionLimits(BaseModel):
    """Per-arm motion limits (DESIGN §8.2–8.4). Quantities accept units: ``"0.5 mm"``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_step: Length = Field(0.5e-3, gt=0, description="translation per servo command")
    max_speed: Speed = Field(20e-3, gt=0, description="repositioning speed cap")
    max_angular_step: Angle = Field(math.radians(2.0), gt=0, description="rotation per command")
    workspace: WorkspaceEnvelope = Field(default_factory=WorkspaceEnvelope)
    control_period: Duration = Field(
        0.1, gt=0, description="nominal dt of the first command, before one has been sent"
    )
    max_kinematic_age: Duration = Field(0.1, gt=0, description="freshness of measured_cp")


@dataclass(frozen=True)
class MotionCommand:
    """What the driver last sent, in the camera frame (poses) or radians (jaw).

    Attributes:
        kind: ``servo_cp``, ``jaw_servo``, ``hold`` or ``safe_hold``.
        goal, sent: the requested and the actually sent pose (``servo_cp`` only).
        clamped: the step was shortened by a cap (normal motion limiting).
        step: translation of this command, metres; ``cap`` the cap that applied.
    """

    device: str
    owner: str
    kind: str
    t: float
    goal: Pose | None = None
    sent: Pose | None = None
    clamped: bool = False
    step: float = 0.0
    cap: float = 0.0
    jaw_goal: float | None = None
    jaw_sent: float | None = None


# --------------------------------------------------------------------------------------------
# The driver
# --------------------------------------------------------------------------------------------


class ArmDriver:
    """Camera-frame, limit-checked, gated commands to one :class:`Arm`.

    Args:
        arm: the arm (CRTK semantics, base frame).
        T_base_camera: registration mapping camera-frame coordinates into the arm's base frame.
        clock: the run clock.
        limits: motion limits.
        gate: the runtime's command gate (default :func:`allow_all`).
        recorder: audit log; every command and refusal is recorded.
        expected_tool: the tool readiness requires (``None``: any tool).
    """

    def __init__(
        self,
        arm: Arm,
        T_base_camera: Pose,
        clock: Clock,
        limits: MotionLimits | None = None,
        *,
        gate: Gate = allow_all,
        recorder: EventSink | None = None,
        expected_tool: str | None = None,
    ) -> None:
        self._arm = arm
        self._T_base_camera = T_base_camera
        self._T_camera_base = T_base_camera.inverse()
        self._clock = clock
        self._limits = limits if limits is not None else MotionLimits()
        self._gate = gate
        self._recorder = recorder
        self._expected_tool = expected_tool
        self._lock = threading.Lock()  # last_command is also written by safe_hold's thread
        self._last_command: MotionCommand | None = None
        self._last_servo_t: float | None = None

    @property
    def name(self) -> str:
        return self._arm.name

    @property
    def arm(self) -> Arm:
        return self._arm

    @property
    def limits(self) -> MotionLimits:
        return self._limits

    @property
    def T_base_camera(self) -> Pose:  # noqa: N802 - the transform's written name, as in config
        return self._T_base_camera

    @property
    def last_command(self) -> MotionCommand | None:
        with self._lock:
            return self._last_command

    # ---------------------------------------------------------------- frames and state

    def to_base(self, pose_camera: Pose) -> Pose:
        return self._T_base_camera @ pose_camera

    def to_camera(self, pose_base: Pose) -> Pose:
        return self._T_camera_base @ pose_base

    def measured_cp_camera(self) -> Stamped[Pose]:
        """The arm's measured tool-tip pose, in the camera frame, with its stamp."""
        measured = self._arm.measured_cp()
        return Stamped(self.to_camera(measured.value), measured.stamp)

    def measured_cf_camera(self) -> Stamped[Wrench]:
        """The wrench the environment exerts on the tool tip (CRTK ``measured_cf``), its axes
        turned into the camera frame, with its stamp."""
        measured = self._arm.measured_cf()
        return Stamped(measured.value.rotated(self._T_camera_base.rotation), measured.stamp)

    def setpoint_cp_camera(self) -> Stamped[Pose]:
        setpoint = self._arm.setpoint_cp()
        return Stamped(self.to_camera(setpoint.value), setpoint.stamp)

    def kinematic_age(self, now: float | None = None) -> float:
        """Seconds since the arm's last kinematic measurement."""
        now = self._clock.now() if now is None else now
        return now - self._arm.measured_cp().stamp

    def readiness(self) -> tuple[bool, str]:
        """(ready, why): enabled, homed, no fault, expected tool (DESIGN §8.1)."""
        status = self._arm.operating_state().value
        problems: list[str] = []
        if status.state is OperatingState.FAULT:
            problems.append("arm is in FAULT")
        elif status.state is not OperatingState.ENABLED:
            problems.append(f"arm is {status.state.value}, not ENABLED")
        if not status.is_homed:
            problems.append("arm is not homed")
        if self._expected_tool is not None and self._arm.tool != self._expected_tool:
            problems.append(f"tool is {self._arm.tool!r}, expected {self._expected_tool!r}")
        return (not problems, "; ".join(problems) if problems else "ready")

    def check_target(self, goal_camera: Pose) -> None:
        """Raise :class:`TargetRefused` if ``goal_camera`` is outside the workspace envelope."""
        envelope = self._limits.workspace
        if not envelope.contains(goal_camera.position):
            raise TargetRefused(
                f"{self.name}: target {_mm(goal_camera.position)} mm is outside the workspace "
                f"envelope {_mm(envelope.min_xyz)}..{_mm(envelope.max_xyz)} mm (camera frame)"
            )

    # ---------------------------------------------------------------- commands

    def servo_cp(self, goal_camera: Pose, owner: str, max_speed: float | None = None) -> Pose:
        """One limited servo step toward ``goal_camera``; returns the camera pose actually sent.

        Args:
            goal_camera: target tool-tip pose in the camera frame.
            owner: the skill (node) commanding, for the gate and the log.
            max_speed: a lower speed cap for this command (e.g. 5 mm/s while cutting); it can
                only lower :attr:`MotionLimits.max_speed`, never raise it.

        Raises:
            TargetRefused: goal outside the envelope, or kinematics too old to step from.
            CommandInhibited: from the gate, or the arm is not ready.
            ValueError: a non-positive ``max_speed``.
        """
        try:
            self.check_target(goal_camera)
        except TargetRefused as refusal:
            self._log("motion.refused", owner=owner, kind="servo_cp", goal=goal_camera,
                      reason=str(refusal))
            raise
        if max_speed is not None and not (math.isfinite(max_speed) and max_speed > 0):
            raise ValueError(f"max_speed must be a positive speed, got {max_speed}")
        speed = self._limits.max_speed if max_speed is None else min(
            max_speed, self._limits.max_speed
        )
        self._gate(self.name, owner)
        self._require_ready(owner, "servo_cp")
        now = self._clock.now()
        age = self.kinematic_age(now)
        if age > self._limits.max_kinematic_age:
            reason = (
                f"{self.name}: kinematics are {age * 1e3:.0f} ms old (limit "
                f"{self._limits.max_kinematic_age * 1e3:.0f} ms); no step is computed from them"
            )
            self._log("motion.refused", owner=owner, kind="servo_cp", goal=goal_camera,
                      reason=reason)
            raise TargetRefused(reason)
        with self._lock:
            last = self._last_servo_t
        dt = self._limits.control_period if last is None else max(0.0, now - last)
        cap = min(self._limits.max_step, speed * dt)
        start = self.setpoint_cp_camera().value
        step_pose, clamped = limit_step(start, goal_camera, cap, self._limits.max_angular_step)
        sent = self.to_camera(self._arm.servo_cp(self.to_base(step_pose)))
        command = MotionCommand(
            device=self.name, owner=owner, kind="servo_cp", t=now, goal=goal_camera, sent=sent,
            clamped=clamped, step=start.distance_to(sent), cap=cap,
        )
        with self._lock:
            self._last_servo_t = now
            self._last_command = command
        self._log("motion.command", owner=owner, kind="servo_cp", goal=goal_camera, sent=sent,
                  clamped=clamped, step=command.step, cap=cap, speed=speed, dt=dt)
        return sent

    def jaw_servo(self, angle: float, owner: str) -> float:
        """Jaw goal, radians, within the tool's limits; returns the angle actually sent.

        Raises:
            TargetRefused: outside the tool's jaw limits (or not finite).
            CommandInhibited: from the gate, or the arm is not ready.
        """
        low, high = self._arm.jaw.limits
        if not (math.isfinite(angle) and low <= angle <= high):
            reason = (
                f"{self.name}: jaw angle {math.degrees(angle):.1f}° is outside the tool's limits "
                f"{math.degrees(low):.1f}°..{math.degrees(high):.1f}°"
            )
            self._log("motion.refused", owner=owner, kind="jaw_servo", jaw_goal=angle,
                      reason=reason)
            raise TargetRefused(reason)
        self._gate(self.name, owner)
        self._require_ready(owner, "jaw_servo")
        sent = self._arm.jaw.servo_jp(angle)
        command = MotionCommand(
            device=self.name, owner=owner, kind="jaw_servo", t=self._clock.now(),
            jaw_goal=angle, jaw_sent=sent,
        )
        with self._lock:
            self._last_command = command
        self._log("motion.command", owner=owner, kind="jaw_servo", jaw_goal=angle, jaw_sent=sent)
        return sent

    def hold(self, owner: str) -> None:
        """Hold the current pose (gated like every command a skill sends)."""
        self._gate(self.name, owner)
        self._send_hold(owner, "hold")

    def safe_hold(self, reason: str) -> None:
        """Hold, bypassing the gate: the safe stop's path, callable from any thread."""
        self._send_hold("safe_stop", "safe_hold", reason=reason)

    # ---------------------------------------------------------------- internals

    def _send_hold(self, owner: str, kind: str, **fields: Any) -> None:
        self._arm.hold()
        command = MotionCommand(device=self.name, owner=owner, kind=kind, t=self._clock.now())
        with self._lock:
            self._last_command = command
        self._log("motion.command", owner=owner, kind=kind, **fields)

    def _require_ready(self, owner: str, kind: str) -> None:
        ready, why = self.readiness()
        if not ready:
            reason = f"{self.name} not ready: {why}"
            self._log("motion.refused", owner=owner, kind=kind, reason=reason)
            raise CommandInhibited(reason)

    def _log(self, event: str, **fields: Any) -> None:
        if self._recorder is not None:
            self._recorder.event(event, device=self.name, **fields)


def _mm(xyz: npt.ArrayLike) -> str:
    values = np.asarray(xyz, dtype=np.float64) * 1e3
    return "(" + ", ".join(f"{v:.1f}" for v in values) + ")"
