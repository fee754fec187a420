"""The test kit behaves as documented: users' skill tests rely on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from executive.clock import ManualClock as ClockManualClock
from executive.devices.interfaces import (
    Arm,
    EnergyMode,
    EnergyUnit,
    Jaw,
    OperatingState,
    Wrench,
)
from executive.geometry import Pose
from executive.testing import (
    DEFAULT_ARM_POSE,
    FakeArm,
    FakeDeviceError,
    FakeEnergyUnit,
    FakeJaw,
    ManualClock,
)


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


def test_fakes_implement_the_device_protocols(clock: ManualClock) -> None:
    assert isinstance(FakeArm(clock), Arm)
    assert isinstance(FakeJaw(clock), Jaw)
    assert isinstance(FakeEnergyUnit(clock), EnergyUnit)
    assert ManualClock is ClockManualClock


# ----------------------------------------------------------------------------- arm


def test_servo_goal_is_reached_at_the_next_measurement(clock: ManualClock) -> None:
    arm = FakeArm(clock)
    goal = DEFAULT_ARM_POSE.with_position([0.01, 0.0, -0.12])
    assert arm.servo_cp(goal) is goal
    clock.advance(0.1)
    measured = arm.measured_cp()
    np.testing.assert_allclose(measured.value.position, goal.position)
    assert measured.stamp == 0.1
    assert arm.setpoint_cp().value is goal
    assert [(c.kind, c.t, c.accepted) for c in arm.commands] == [("servo_cp", 0.0, True)]


def test_first_order_lag(clock: ManualClock) -> None:
    arm = FakeArm(clock, lag=0.1)
    start = DEFAULT_ARM_POSE.position
    arm.servo_cp(DEFAULT_ARM_POSE.with_position(start + np.array([0.01, 0.0, 0.0])))
    clock.advance(0.1)  # one time constant: 63 % of the way
    moved = arm.measured_cp().value.position[0] - start[0]
    assert moved == pytest.approx(0.01 * (1 - math.exp(-1)))


def test_kinematic_bias_shows_in_measured_cp_only(clock: ManualClock) -> None:
    bias = Pose.from_translation([0.003, 0.0, 0.0])
    arm = FakeArm(clock, bias=bias)
    np.testing.assert_allclose(
        arm.measured_cp().value.position - arm.true_cp().position, [0.003, 0.0, 0.0]
    )


def test_fault_stops_the_arm_and_commands_have_no_effect(clock: ManualClock) -> None:
    arm = FakeArm(clock)
    arm.fault()
    assert arm.operating_state().value.state is OperatingState.FAULT
    arm.servo_cp(DEFAULT_ARM_POSE.with_position([0.02, 0.0, -0.12]))
    assert arm.commands[-1].accepted is False
    assert arm.servo_goals == []
    np.testing.assert_allclose(arm.measured_cp().value.position, DEFAULT_ARM_POSE.position)
    arm.enable()
    assert arm.operating_state().value.state is OperatingState.ENABLED


def test_disable(clock: ManualClock) -> None:
    arm = FakeArm(clock)
    arm.disable()
    assert arm.operating_state().value.state is OperatingState.DISABLED
    arm.jaw.servo_jp(0.3)
    assert arm.jaw.commands[-1].accepted is False
    assert arm.jaw.angle == 0.0


def test_freeze_stops_updating_stamps_and_pose(clock: ManualClock) -> None:
    arm = FakeArm(clock)
    clock.advance(0.5)
    arm.freeze()
    arm.servo_cp(DEFAULT_ARM_POSE.with_position([0.02, 0.0, -0.12]))
    clock.advance(0.3)
    measured = arm.measured_cp()
    assert measured.stamp == 0.5
    np.testing.assert_allclose(measured.value.position, DEFAULT_ARM_POSE.position)
    assert arm.measured_js().stamp == 0.5
    assert arm.jaw.measured_jp().stamp == 0.5
    arm.unfreeze()
    assert arm.measured_cp().stamp == 0.8


def test_measured_cf_is_the_load_at_the_true_pose_and_zero_without_one(
        clock: ManualClock) -> None:
    assert (FakeArm(clock).measured_cf().value.force == 0.0).all()
    bias = Pose.from_translation([0.003, 0.0, 0.0])
    # a spring to where the tool truly starts, 50 mN/mm
    anchor = (bias.inverse() @ DEFAULT_ARM_POSE).position

    def spring(pose: Pose) -> Wrench:
        return Wrench(-50.0 * (pose.position - anchor), np.zeros(3))

    arm = FakeArm(clock, bias=bias, load=spring)
    assert np.abs(arm.measured_cf().value.force).max() < 1e-12
    arm.servo_cp(DEFAULT_ARM_POSE.with_position(DEFAULT_ARM_POSE.position + [0.0, 0.002, 0.0]))
    clock.advance(0.1)
    reading = arm.measured_cf()
    np.testing.assert_allclose(reading.value.force, [0.0, -0.1, 0.0], atol=1e-12)
    assert reading.stamp == 0.1
    arm.freeze()
    clock.advance(0.2)
    assert arm.measured_cf().stamp == 0.1  # a stalled stream stalls the wrench too


def test_hold_keeps_the_current_pose(clock: ManualClock) -> None:
    arm = FakeArm(clock, lag=0.1)
    arm.servo_cp(DEFAULT_ARM_POSE.with_position([0.01, 0.0, -0.12]))
    clock.advance(0.05)
    arm.hold()
    held = arm.true_cp().position.copy()
    clock.advance(1.0)
    np.testing.assert_allclose(arm.true_cp().position, held)
    assert arm.commands[-1].kind == "hold"


# ----------------------------------------------------------------------------- jaw


def test_jaw_shows_effort_only_when_closed_on_tissue(clock: ManualClock) -> None:
    jaw = FakeJaw(clock, angle=math.radians(40))
    jaw.holding_tissue = True
    assert jaw.measured_jf().value == 0.0  # open: nothing held
    jaw.servo_jp(math.radians(-10))
    assert jaw.is_closed
    assert jaw.measured_jf().value == pytest.approx(jaw.holding_effort)
    jaw.holding_tissue = False
    assert jaw.measured_jf().value == 0.0


def test_jaw_raises_past_its_limits(clock: ManualClock) -> None:
    jaw = FakeJaw(clock)
    with pytest.raises(ValueError, match="limits"):
        jaw.servo_jp(math.radians(85))
    assert jaw.commands == []
    assert jaw.limits == pytest.approx((math.radians(-40), math.radians(80)))


# ----------------------------------------------------------------------------- energy unit


def test_energy_unit_records_edges_with_time_and_mode(clock: ManualClock) -> None:
    unit = FakeEnergyUnit(clock)
    unit.off()  # not an edge
    clock.advance(1.0)
    unit.on(EnergyMode.CUT)
    unit.on(EnergyMode.CUT)  # not an edge
    clock.advance(0.5)
    unit.off()
    assert [(e.t, e.on, e.mode) for e in unit.edges] == [
        (1.0, True, EnergyMode.CUT), (1.5, False, None)
    ]
    assert unit.on_intervals() == [(1.0, 1.5, EnergyMode.CUT)]
    assert [name for _, name, _ in unit.calls] == ["off", "on", "on", "off"]


def test_watchdog_turns_the_unit_off_when_keep_alives_stop(clock: ManualClock) -> None:
    unit = FakeEnergyUnit(clock, watchdog=0.2)
    unit.on(EnergyMode.CUT)
    for _ in range(3):
        clock.advance(0.125)
        unit.keep_alive()
    assert unit.is_on
    clock.advance(0.5)  # the host stopped refreshing at t = 0.375
    assert not unit.poll()
    assert unit.edges[-1].t == pytest.approx(0.575)
    assert unit.edges[-1].cause == "watchdog"
    assert unit.keep_alives == [0.125, 0.25, 0.375]


def test_pedal_and_fault_are_reported_in_state(clock: ManualClock) -> None:
    unit = FakeEnergyUnit(clock)
    unit.pedal_pressed = True
    unit.fault = "overcurrent"
    state = unit.state().value
    assert state.pedal_pressed
    assert state.fault == "overcurrent"
    assert not state.on


def test_raise_on_next_call_fails_once_and_changes_nothing(clock: ManualClock) -> None:
    unit = FakeEnergyUnit(clock)
    unit.on(EnergyMode.COAG)
    unit.raise_on_next_call()
    with pytest.raises(FakeDeviceError):
        unit.off()
    assert unit.is_on  # the off never arrived
    unit.off()
    assert not unit.is_on


def test_disconnect_fails_every_call_until_reconnect(clock: ManualClock) -> None:
    unit = FakeEnergyUnit(clock)
    unit.disconnect()
    for call in (unit.off, unit.keep_alive, unit.state):
        with pytest.raises(FakeDeviceError):
            call()
    unit.reconnect()
    unit.off()
    assert unit.calls[-1][1] == "off"
