"""Simulated PSMs implementing the executive's ``Arm`` and ``Jaw`` protocols (CRTK semantics).

The PSM's kinematics are simulated here, not by MuJoCo joints: the instrument is a mocap body
the world places where this model says the tool really is.

* ``_kinematic`` is the pose the arm's kinematics believe (base frame); ``measured_cp`` reports
  it with small seeded noise. The tool really is at ``_kinematic ∘ bias``: a fixed rigid
  error in the tool frame, so the reported and true tips differ by exactly the configured
  translation and rotation (default 3 mm, 2°), and commanding a pose puts the true tool off by
  the same amount, as an uncalibrated dVRK does.
* ``servo_cp`` sets the goal; the kinematic pose tracks it with a first-order lag within
  velocity limits. ``move_cp`` interpolates the setpoint (linear position, slerp rotation).
* ``measured_cf`` reports the load the world puts on the tool (:meth:`SimPSM.set_load_source`:
  for the FBF, the grasped tissue's pull on the jaws) in the base frame, with seeded noise of
  ``force_noise`` per reading, drawn from a generator of its own so that reading forces never
  changes a run's course.
* Fault hooks for tests: :meth:`SimPSM.inject_fault` (``"fault"`` drops to FAULT, ``"stale"``
  stops updating measurement stamps, ``"freeze"`` stops motion while still reporting).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation, Slerp

from executive.devices.interfaces import ArmStatus, OperatingState, Stamped, Wrench
from executive.geometry import Pose
from sim.config import ArmConfig
from sim.instruments import SHAFT_HALF_LENGTH, shaft_back

FBF_LIMITS = (math.radians(-40.0), math.radians(80.0))
PCH_LIMITS = (0.0, 0.0)  # the hook has no jaw


def rotvec_to_matrix(v: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rodrigues' formula; plain numpy because this runs every control period."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    out: npt.NDArray[np.float64] = np.eye(3) + math.sin(angle) * kx
    out += (1.0 - math.cos(angle)) * (kx @ kx)
    return out


def matrix_to_rotvec(r: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    cos = min(max((float(np.trace(r)) - 1.0) / 2.0, -1.0), 1.0)
    angle = math.acos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    if angle > math.pi - 1e-6:  # near π the antisymmetric part vanishes; use scipy there
        return np.asarray(Rotation.from_matrix(r).as_rotvec(), dtype=np.float64)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return np.asarray(axis * (angle / (2.0 * math.sin(angle))), dtype=np.float64)


def _step_towards(
    position: npt.NDArray[np.float64],
    rotation: npt.NDArray[np.float64],
    goal: Pose,
    alpha: float,
    max_dp: float,
    max_dr: float,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """One lag step toward ``goal``, each increment clamped to the velocity limits."""
    dp = (goal.position - position) * alpha
    n = float(np.linalg.norm(dp))
    if n > max_dp:
        dp *= max_dp / n
    rel = matrix_to_rotvec(rotation.T @ goal.rotation) * alpha
    a = float(np.linalg.norm(rel))
    if a > max_dr:
        rel *= max_dr / a
    return position + dp, rotation @ rotvec_to_matrix(rel)


def bias_pose(config: ArmConfig, rng: np.random.Generator) -> Pose:
    """The arm's kinematic bias: configured magnitudes, seeded directions."""
    axis_t = rng.normal(size=3)
    axis_r = rng.normal(size=3)
    return Pose.from_rotvec(
        axis_t / np.linalg.norm(axis_t) * config.bias_translation,
        axis_r / np.linalg.norm(axis_r) * config.bias_rotation,
    )


@dataclass
class _Trajectory:
    start: Pose
    goal: Pose
    t0: float
    duration: float


class SimJaw:
    """A tool's jaw: a lagged angle that tissue stops at the hold angle."""

    def __init__(self, arm: SimPSM, limits: tuple[float, float], lag: float) -> None:
        self._arm = arm
        self._limits = limits
        self._lag = lag
        self._command = limits[1] * 0.5 if limits[1] > limits[0] else limits[0]
        self._free = self._command  # where the jaws would be with nothing between them
        self._stop = min(0.0, limits[1])  # jaws meet at 0 (or tissue stops them)
        self._stiffness = 0.5
        self._target: float | None = None  # move_jp interpolation goal
        self._move_speed = math.radians(120.0)

    @property
    def limits(self) -> tuple[float, float]:
        return self._limits

    def measured_jp(self) -> Stamped[float]:
        return Stamped(self.angle, self._arm.measurement_stamp)

    def measured_jf(self) -> Stamped[float]:
        return Stamped(self.effort, self._arm.measurement_stamp)

    def setpoint_jp(self) -> Stamped[float]:
        return Stamped(self._command, self._arm.now())

    def servo_jp(self, angle: float) -> float:
        self._target = None
        self._command = float(np.clip(angle, *self._limits))
        return self._command

    def move_jp(self, angle: float) -> float:
        self._target = float(np.clip(angle, *self._limits))
        return self._target

    @property
    def angle(self) -> float:
        """Measured jaw angle: the free angle, but never below what stops the jaws."""
        return max(self._free, self._stop)

    @property
    def effort(self) -> float:
        """Squeeze effort (N·m): stiffness times how far the command presses past the stop."""
        return self._stiffness * max(self._stop - self._free, 0.0)

    @property
    def free_angle(self) -> float:
        return self._free

    def set_stop(self, stop: float, stiffness: float) -> None:
        self._stop, self._stiffness = stop, stiffness

    def update(self, dt: float, moving: bool) -> None:
        if self._target is not None:
            step = self._move_speed * dt
            delta = self._target - self._command
            self._command += float(np.clip(delta, -step, step))
            if abs(self._target - self._command) < 1e-9:
                self._target = None
        if moving and self._lag > 0:
            self._free += (self._command - self._free) * (1.0 - math.exp(-dt / self._lag))
        elif moving:
            self._free = self._command


class SimPSM:
    """One simulated PSM with its tool, in its base frame (RCM at the origin)."""

    def __init__(
        self,
        name: str,
        config: ArmConfig,
        base_in_world: Pose,
        home_in_base: Pose,
        rng: np.random.Generator,
        clock: _Now,
        force_rng: np.random.Generator | None = None,
    ) -> None:
        self._name = name
        self._config = config
        self._tool = config.tool
        self.base_in_world = base_in_world
        self.bias = bias_pose(config, rng)
        self._rng = rng
        self._clock = clock
        # Home is where the *true* tool sits at start, so the scene is the same whatever bias.
        start = home_in_base @ self.bias.inverse()
        self._kp = start.position.copy()
        self._kR = start.rotation.copy()
        self._setpoint = start
        self._trajectory: _Trajectory | None = None
        self._state = OperatingState.ENABLED
        self._homed = True
        self._stale = False
        self._frozen = False
        self._stamp = clock.now()
        self._noise = np.zeros(6)
        self._measured_cache: Pose | None = None
        self._load_source: Callable[[], npt.NDArray[np.float64]] | None = None
        self._force_rng = force_rng if force_rng is not None else np.random.default_rng(0)
        self._force_cache: tuple[float, Wrench] | None = None
        limits = FBF_LIMITS if self._tool == "fbf" else PCH_LIMITS
        self._jaw = SimJaw(self, limits, config.jaw_lag)

    # ------------------------------------------------------------------ Arm protocol
    @property
    def name(self) -> str:
        return self._name

    @property
    def tool(self) -> str:
        return self._tool

    @property
    def jaw(self) -> SimJaw:
        return self._jaw

    def now(self) -> float:
        return self._clock.now()

    @property
    def measurement_stamp(self) -> float:
        return self._stamp

    def operating_state(self) -> Stamped[ArmStatus]:
        busy = self._trajectory is not None
        return Stamped(ArmStatus(self._state, self._homed, busy), self._stamp)

    @property
    def _kinematic(self) -> Pose:
        return Pose(self._kp, self._kR)

    def measured_cp(self) -> Stamped[Pose]:
        if self._measured_cache is None:
            noise = Pose(self._noise[:3], rotvec_to_matrix(self._noise[3:]))
            self._measured_cache = self._kinematic @ noise
        return Stamped(self._measured_cache, self._stamp)

    def setpoint_cp(self) -> Stamped[Pose]:
        return Stamped(self._setpoint, self._clock.now())

    def measured_js(self) -> Stamped[npt.NDArray[np.float64]]:
        return Stamped(self._joints(self._kinematic), self._stamp)

    def measured_cf(self) -> Stamped[Wrench]:
        """The world's load on the tool tip, base frame, with noise; one draw per measurement
        (a stale arm repeats its last reading, as its other measurements do; a frozen one
        keeps measuring, as they do)."""
        stamp = self._stamp
        if self._force_cache is not None and (self._force_cache[0] == stamp or self._stale):
            return Stamped(self._force_cache[1], self._force_cache[0])
        world = np.zeros(3) if self._load_source is None else self._load_source()
        force = self.base_in_world.rotation.T @ world
        force = force + self._force_rng.normal(0.0, self._config.force_noise, 3)
        wrench = Wrench(np.asarray(force, dtype=np.float64), np.zeros(3))
        self._force_cache = (stamp, wrench)
        return Stamped(wrench, stamp)

    def servo_cp(self, goal: Pose) -> Pose:
        if self._state is not OperatingState.ENABLED:
            return self._setpoint  # a disabled or faulted arm takes no goal: nothing sent
        self._trajectory = None
        self._setpoint = goal
        return goal

    def move_cp(self, goal: Pose) -> Pose:
        if self._state is not OperatingState.ENABLED:
            return self._setpoint
        start = self._setpoint
        c = self._config
        angle = start.angle_to(goal)
        duration = max(start.distance_to(goal) / c.move_speed, angle / c.move_angular_speed)
        self._trajectory = _Trajectory(start, goal, self._clock.now(), max(duration, 1e-6))
        return goal

    def hold(self) -> None:
        self._trajectory = None
        self._setpoint = self._kinematic

    def teleport(self, true_pose: Pose) -> None:
        """Place the true tool at ``true_pose`` (base frame) at once; for test set-ups."""
        kinematic = true_pose @ self.bias.inverse()
        self._kp, self._kR = kinematic.position.copy(), kinematic.rotation.copy()
        self._setpoint = kinematic
        self._measured_cache = None
        self._trajectory = None

    # ------------------------------------------------------------------ fault hooks
    def inject_fault(self, kind: str) -> None:
        """``"fault"``: drop to FAULT; ``"stale"``: stop updating stamps; ``"freeze"``: stop."""
        if kind == "fault":
            self._state = OperatingState.FAULT
            self._trajectory = None
            self._setpoint = self._kinematic
        elif kind == "stale":
            self._stale = True
        elif kind == "freeze":
            self._frozen = True
        else:
            raise ValueError(f"unknown fault kind {kind!r}; use 'fault', 'stale' or 'freeze'")

    def clear_faults(self) -> None:
        self._state = OperatingState.ENABLED
        self._stale = self._frozen = False

    def set_operating_state(self, state: OperatingState, homed: bool = True) -> None:
        self._state, self._homed = state, homed

    # ------------------------------------------------------------------ world side
    def set_load_source(self, source: Callable[[], npt.NDArray[np.float64]] | None) -> None:
        """Where :meth:`measured_cf` reads the force (world frame, N) the world exerts on the
        tool now; torques are not modelled (reported as zero)."""
        self._load_source = source
        self._force_cache = None

    @property
    def true_pose(self) -> Pose:
        """Where the tool really is, base frame."""
        return self._kinematic @ self.bias

    @property
    def true_pose_world(self) -> Pose:
        return self.base_in_world @ self.true_pose

    def true_world_arrays(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(position, rotation) of the true tool in the world, without building Poses."""
        b, w = self.bias, self.base_in_world
        p = w.rotation @ (self._kp + self._kR @ b.position) + w.position
        return p, w.rotation @ self._kR @ b.rotation

    def update(self, dt: float) -> None:
        """Advance one control period (called by the world)."""
        now = self._clock.now()
        moving = self._state is OperatingState.ENABLED and not self._frozen
        if self._trajectory is not None and moving:
            tr = self._trajectory
            s = min((now - tr.t0) / tr.duration, 1.0)
            s = s * s * (3.0 - 2.0 * s)  # smooth start and stop
            rots = Rotation.from_matrix(np.stack([tr.start.rotation, tr.goal.rotation]))
            rotation = Slerp([0.0, 1.0], rots)(s).as_matrix()
            position = (1.0 - s) * tr.start.position + s * tr.goal.position
            self._setpoint = Pose(position, rotation)
            if s >= 1.0:
                self._trajectory = None
        c = self._config
        if moving:
            alpha = 1.0 - math.exp(-dt / c.lag) if c.lag > 0 else 1.0
            self._kp, self._kR = _step_towards(
                self._kp, self._kR, self._setpoint, alpha, c.max_speed * dt,
                c.max_angular_speed * dt,
            )
        self._jaw.update(dt, moving)
        if not self._stale:
            # Drawn every period (not on query) so the noise sequence, and so the run, does not
            # depend on how often a caller reads the measurement.
            self._noise[:3] = self._rng.normal(0.0, c.noise_translation, 3)
            self._noise[3:] = self._rng.normal(0.0, c.noise_rotation, 3)
            self._measured_cache = None
            self._stamp = now

    def shaft_in_world(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre, unit axis) of the shaft, from the wrist back toward the RCM."""
        p, r = self.true_world_arrays()
        back = r @ shaft_back(self._tool) + p
        rcm = self.base_in_world.position
        axis = rcm - back
        axis /= np.linalg.norm(axis)
        return back + axis * SHAFT_HALF_LENGTH, axis

    def _joints(self, pose: Pose) -> npt.NDArray[np.float64]:
        """Approximate PSM joints (outer yaw, pitch, insertion, roll, wrist pitch, yaw)."""
        wrist = pose.apply(shaft_back(self._tool))
        yaw = math.atan2(wrist[0], -wrist[2])
        pitch = math.atan2(-wrist[1], math.hypot(wrist[0], wrist[2]))
        insertion = float(np.linalg.norm(wrist))
        axis = -wrist / max(insertion, 1e-9)
        shaft = Rotation.align_vectors([[0.0, 0.0, 1.0]], [-axis])[0].as_matrix()
        relative = shaft.T @ pose.rotation
        roll, wpitch, wyaw = Rotation.from_matrix(relative).as_euler("zyx")
        return np.array([yaw, pitch, insertion, roll, wpitch, wyaw], dtype=np.float64)


class _Now(Protocol):
    """What an arm needs of the clock (the world's sim time)."""

    def now(self) -> float: ...
