"""ArmDriver: camera-frame targets, clamped servo steps, refusals, the command gate."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from executive.devices.interfaces import Wrench
from executive.errors import CommandInhibited, TargetRefused
from executive.geometry import Pose
from executive.motion import ArmDriver, MotionLimits, WorkspaceEnvelope
from executive.recorder import Recorder
from executive.testing import FakeArm, ManualClock

# Camera above the arm's base, looking down: camera x = base x, camera y = -base y,
# camera z (forward) = -base z.
T_BASE_CAMERA = Pose.from_rotvec([0.02, -0.01, 0.05], [math.pi, 0.0, 0.0])
START_CAMERA = Pose.from_translation([0.0, 0.0, 0.1])
MM = 1e-3


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture
def arm(clock: ManualClock) -> FakeArm:
    return FakeArm(clock, "PSM1", "pch", pose=T_BASE_CAMERA @ START_CAMERA)


@pytest.fixture
def recorder(clock: ManualClock) -> Recorder:
    return Recorder(None, clock, keep_in_memory=True)


@pytest.fixture
def driver(arm: FakeArm, clock: ManualClock, recorder: Recorder) -> ArmDriver:
    return ArmDriver(arm, T_BASE_CAMERA, clock, recorder=recorder, expected_tool="pch")


def offset(dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> Pose:
    return START_CAMERA.with_position(START_CAMERA.position + np.array([dx, dy, dz]))


# ----------------------------------------------------------------------------- frames


def test_registration_round_trip(driver: ArmDriver) -> None:
    pose = Pose.from_rotvec([0.01, -0.02, 0.09], [0.1, 0.2, -0.3])
    back = driver.to_camera(driver.to_base(pose))
    np.testing.assert_allclose(back.position, pose.position, atol=1e-12)
    np.testing.assert_allclose(back.rotation, pose.rotation, atol=1e-12)


def test_measurements_come_back_in_the_camera_frame(driver: ArmDriver, clock: ManualClock) -> None:
    clock.advance(0.25)
    measured = driver.measured_cp_camera()
    np.testing.assert_allclose(measured.value.position, START_CAMERA.position, atol=1e-12)
    assert measured.stamp == 0.25


def test_the_measured_wrench_comes_back_with_camera_axes(clock: ManualClock) -> None:
    # 0.2 N along the base's x: the camera frame sees it along its own x turned by the
    # registration (a half turn about x keeps x; a wrench has no position to move)
    push = Wrench(np.array([0.2, 0.0, 0.0]), np.array([0.0, 0.01, 0.0]))
    driver = ArmDriver(FakeArm(clock, load=lambda pose: push), T_BASE_CAMERA, clock)
    clock.advance(0.25)
    measured = driver.measured_cf_camera()
    rotation = T_BASE_CAMERA.inverse().rotation
    np.testing.assert_allclose(measured.value.force, rotation @ push.force, atol=1e-12)
    np.testing.assert_allclose(measured.value.torque, rotation @ push.torque, atol=1e-12)
    assert measured.value.torque[1] == pytest.approx(-0.01)
    assert measured.stamp == 0.25


def test_a_goal_within_the_step_cap_is_sent_exactly_in_the_base_frame(
    driver: ArmDriver, arm: FakeArm
) -> None:
    goal = offset(dx=0.3 * MM)
    sent = driver.servo_cp(goal, owner="approach")
    np.testing.assert_allclose(sent.position, goal.position, atol=1e-12)
    (received,) = arm.servo_goals
    np.testing.assert_allclose(received.position, (T_BASE_CAMERA @ goal).position, atol=1e-12)
    assert driver.last_command is not None
    assert not driver.last_command.clamped


# ----------------------------------------------------------------------------- step and speed


def test_step_toward_a_far_goal_is_clamped_to_max_step_along_the_line(
    driver: ArmDriver,
) -> None:
    goal = offset(dx=3 * MM, dy=4 * MM)  # 5 mm away
    sent = driver.servo_cp(goal, owner="approach")
    step = sent.position - START_CAMERA.position
    assert np.linalg.norm(step) == pytest.approx(0.5 * MM)
    np.testing.assert_allclose(step / np.linalg.norm(step), [0.6, 0.8, 0.0], atol=1e-9)
    command = driver.last_command
    assert command is not None
    assert command.clamped
    assert command.goal is goal


def test_speed_cap_uses_the_time_since_the_last_command(
    driver: ArmDriver, clock: ManualClock
) -> None:
    goal = offset(dx=10 * MM)
    first = driver.servo_cp(goal, owner="cut", max_speed=2 * MM)  # first: nominal 0.1 s
    assert first.position[0] == pytest.approx(0.2 * MM)
    clock.advance(0.05)
    second = driver.servo_cp(goal, owner="cut", max_speed=2 * MM)
    assert second.position[0] - first.position[0] == pytest.approx(0.1 * MM)


def test_a_second_command_in_the_same_instant_does_not_move(
    driver: ArmDriver,
) -> None:
    goal = offset(dx=10 * MM)
    first = driver.servo_cp(goal, owner="cut")
    second = driver.servo_cp(goal, owner="cut")
    np.testing.assert_allclose(second.position, first.position, atol=1e-12)


def test_a_skill_cannot_raise_the_configured_speed_cap(
    clock: ManualClock, arm: FakeArm
) -> None:
    limits = MotionLimits(max_step=10 * MM, max_speed=5 * MM)
    driver = ArmDriver(arm, T_BASE_CAMERA, clock, limits)
    sent = driver.servo_cp(offset(dx=50 * MM), owner="reposition", max_speed=1.0)
    assert sent.position[0] == pytest.approx(0.5 * MM)  # 5 mm/s × 0.1 s


def test_rotation_is_limited_per_step(driver: ArmDriver) -> None:
    turn = Pose.from_rotvec([0.0, 0.0, 0.0], [0.0, 0.0, math.radians(10)])
    goal = START_CAMERA.with_rotation(turn.rotation)
    sent = driver.servo_cp(goal, owner="align")
    assert START_CAMERA.angle_to(sent) == pytest.approx(driver.limits.max_angular_step)
    assert driver.last_command is not None
    assert driver.last_command.clamped


def test_bad_speed_is_a_programming_error(driver: ArmDriver) -> None:
    with pytest.raises(ValueError, match="max_speed"):
        driver.servo_cp(offset(), owner="x", max_speed=0.0)


# ----------------------------------------------------------------------------- refusals


def test_goal_outside_the_envelope_is_refused_and_nothing_reaches_the_arm(
    driver: ArmDriver, arm: FakeArm, recorder: Recorder
) -> None:
    far = Pose.from_translation([0.0, 0.0, 0.2])  # 200 mm deep, envelope ends at 160 mm
    with pytest.raises(TargetRefused, match=r"\(0.0, 0.0, 200.0\) mm is outside"):
        driver.servo_cp(far, owner="approach")
    assert arm.commands == []
    assert driver.last_command is None
    assert recorder.events[-1]["event"] == "motion.refused"


def test_nan_goal_is_refused(driver: ArmDriver, arm: FakeArm) -> None:
    with pytest.raises(TargetRefused):
        driver.servo_cp(Pose.from_translation([np.nan, 0.0, 0.1]), owner="follow")
    assert arm.commands == []


def test_jaw_angles_outside_the_tool_limits_are_refused(
    driver: ArmDriver, arm: FakeArm
) -> None:
    with pytest.raises(TargetRefused, match="outside the tool's limits"):
        driver.jaw_servo(math.radians(90), owner="grasp")
    with pytest.raises(TargetRefused):
        driver.jaw_servo(math.radians(-45), owner="grasp")
    assert arm.jaw.commands == []
    assert driver.jaw_servo(math.radians(30), owner="grasp") == pytest.approx(math.radians(30))
    assert len(arm.jaw.commands) == 1


def test_stale_kinematics_refuse_a_step(
    driver: ArmDriver, arm: FakeArm, clock: ManualClock
) -> None:
    arm.freeze()
    clock.advance(0.25)
    assert driver.kinematic_age() == 0.25
    with pytest.raises(TargetRefused, match="kinematics are 250 ms old"):
        driver.servo_cp(offset(dx=0.1 * MM), owner="follow")
    assert arm.commands == []


# ----------------------------------------------------------------------------- readiness


def test_readiness_reports_every_reason(clock: ManualClock) -> None:
    arm = FakeArm(clock, "PSM2", "pch", homed=False)
    arm.fault()
    driver = ArmDriver(arm, T_BASE_CAMERA, clock, expected_tool="fbf")
    ready, why = driver.readiness()
    assert not ready
    assert "FAULT" in why
    assert "not homed" in why
    assert "expected 'fbf'" in why


def test_ready_arm(driver: ArmDriver) -> None:
    assert driver.readiness() == (True, "ready")


def test_no_motion_unless_ready(driver: ArmDriver, arm: FakeArm) -> None:
    arm.disable()
    with pytest.raises(CommandInhibited, match="DISABLED"):
        driver.servo_cp(offset(dx=0.1 * MM), owner="approach")
    with pytest.raises(CommandInhibited):
        driver.jaw_servo(0.0, owner="grasp")
    assert arm.commands == []
    assert arm.jaw.commands == []


# ----------------------------------------------------------------------------- the gate


class RecordingGate:
    def __init__(self, arm: FakeArm, inhibited: bool = False) -> None:
        self.arm = arm
        self.inhibited = inhibited
        self.calls: list[tuple[str, str, int]] = []

    def __call__(self, device: str, owner: str) -> None:
        # Record how many commands the arm had seen when the gate ran: must be "before".
        self.calls.append((device, owner, len(self.arm.commands) + len(self.arm.jaw.commands)))
        if self.inhibited:
            raise CommandInhibited("paused")


def test_gate_runs_before_every_command(clock: ManualClock, arm: FakeArm) -> None:
    gate = RecordingGate(arm)
    driver = ArmDriver(arm, T_BASE_CAMERA, clock, gate=gate)
    driver.servo_cp(offset(dx=0.1 * MM), owner="approach")
    driver.jaw_servo(0.1, owner="grasp")
    driver.hold(owner="hold")
    assert gate.calls == [("PSM1", "approach", 0), ("PSM1", "grasp", 1), ("PSM1", "hold", 2)]


def test_inhibited_gate_means_the_arm_receives_nothing(clock: ManualClock, arm: FakeArm) -> None:
    driver = ArmDriver(arm, T_BASE_CAMERA, clock, gate=RecordingGate(arm, inhibited=True))
    with pytest.raises(CommandInhibited):
        driver.servo_cp(offset(dx=0.1 * MM), owner="approach")
    with pytest.raises(CommandInhibited):
        driver.jaw_servo(0.1, owner="grasp")
    with pytest.raises(CommandInhibited):
        driver.hold(owner="hold")
    assert arm.commands == []
    assert arm.jaw.commands == []


def test_safe_hold_bypasses_the_gate(clock: ManualClock, arm: FakeArm) -> None:
    gate = RecordingGate(arm, inhibited=True)
    driver = ArmDriver(arm, T_BASE_CAMERA, clock, gate=gate)
    driver.safe_hold("operator pause")
    assert [c.kind for c in arm.commands] == ["hold"]
    assert gate.calls == []


# ----------------------------------------------------------------------------- audit


def test_every_command_is_logged(driver: ArmDriver, recorder: Recorder) -> None:
    driver.servo_cp(offset(dx=2 * MM), owner="approach")
    driver.jaw_servo(0.2, owner="grasp")
    driver.hold(owner="hold")
    commands: list[dict[str, Any]] = [e for e in recorder.events if e["event"] == "motion.command"]
    assert [c["kind"] for c in commands] == ["servo_cp", "jaw_servo", "hold"]
    servo = commands[0]
    assert servo["device"] == "PSM1"
    assert servo["owner"] == "approach"
    assert servo["clamped"] is True
    assert servo["goal"]["position"] == pytest.approx([2 * MM, 0.0, 0.1])
    assert servo["sent"]["position"] == pytest.approx([0.5 * MM, 0.0, 0.1])


# ----------------------------------------------------------------------------- limits model


def test_motion_limits_defaults_and_units() -> None:
    limits = MotionLimits()
    assert (limits.max_step, limits.max_speed, limits.control_period) == (0.5e-3, 20e-3, 0.1)
    assert limits.workspace.min_xyz == (-0.06, -0.06, 0.04)
    assert limits.workspace.max_xyz == (0.06, 0.06, 0.16)
    assert MotionLimits(max_step="0.2 mm", max_speed="5 mm/s").max_speed == pytest.approx(5e-3)
    with pytest.raises(ValidationError, match="extra"):
        MotionLimits(max_stepp=1.0)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="below max_xyz"):
        WorkspaceEnvelope(min_xyz=(0.0, 0.0, 0.2), max_xyz=(0.1, 0.1, 0.1))
