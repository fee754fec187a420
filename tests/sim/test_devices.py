"""Simulated PSMs, ESU and clock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from executive.clock import Clock
from executive.devices.interfaces import Arm, EnergyMode, EnergyUnit, OperatingState
from executive.geometry import Pose
from sim.backend import SimBackend, create
from tests.sim.conftest import advance, grasp_at, grasp_target, pull


def test_backend_shape(scene: SimBackend) -> None:
    assert set(scene.arms) == {"psm1", "psm2"}
    assert scene.arms["psm2"].tool == "fbf"
    assert scene.arms["psm1"].tool == "pch"
    assert all(isinstance(a, Arm) for a in scene.arms.values())
    assert isinstance(scene.energy_unit, EnergyUnit)
    assert isinstance(scene.clock, Clock)
    assert set(scene.registrations) == {"psm1", "psm2"}


@pytest.mark.parametrize("name", ["psm1", "psm2"])
def test_bias_offsets_measured_from_true_by_configured_amount(
    fresh: SimBackend, name: str
) -> None:
    arm = fresh.arms[name]
    cfg = fresh.world.config.arms[name]
    advance(fresh, 0.02)
    measured = arm.measured_cp().value
    true = fresh.psm(name).true_pose
    assert measured.distance_to(true) == pytest.approx(cfg.bias_translation, abs=3e-4)
    assert measured.angle_to(true) == pytest.approx(cfg.bias_rotation, abs=3e-3)


@pytest.mark.parametrize("name", ["psm1", "psm2"])
def test_registration_maps_camera_points_into_the_base(fresh: SimBackend, name: str) -> None:
    tool = "pch" if name == "psm1" else "fbf"
    in_camera = fresh.ground_truth.instrument_pose(tool)
    in_base = fresh.registrations[name] @ in_camera
    true = fresh.psm(name).true_pose
    assert in_base.distance_to(true) < 1e-9
    assert in_base.angle_to(true) < 1e-6


def test_servo_tracks_with_lag_within_velocity_limit(fresh: SimBackend) -> None:
    arm = fresh.arms["psm1"]
    cfg = fresh.world.config.arms["psm1"]
    start = fresh.psm("psm1").true_pose
    goal = arm.setpoint_cp().value  # pure translation: the bias' lever arm adds nothing
    goal = goal.with_position(goal.position + np.array([0.01, 0.0, 0.0]))
    assert arm.servo_cp(goal) is goal
    advance(fresh, fresh.world.control_period)
    moved = fresh.psm("psm1").true_pose.distance_to(start)
    assert 0 < moved <= cfg.max_speed * fresh.world.control_period + 1e-9
    advance(fresh, 0.5)
    assert arm.measured_cp().value.distance_to(goal) < 5e-4
    assert arm.setpoint_cp().value is goal


def test_move_cp_interpolates(fresh: SimBackend) -> None:
    arm = fresh.arms["psm2"]
    start = arm.setpoint_cp().value
    goal = start.with_position(start.position + np.array([0.0, 0.01, 0.0]))
    arm.move_cp(goal)
    assert arm.operating_state().value.is_busy
    advance(fresh, 0.25)  # a 10 mm move at 20 mm/s takes 0.5 s
    halfway = arm.setpoint_cp().value.distance_to(start)
    assert 0.002 < halfway < 0.008
    advance(fresh, 0.6)
    assert arm.measured_cp().value.distance_to(goal) < 5e-4
    assert not arm.operating_state().value.is_busy


def test_jaw_limits(fresh: SimBackend) -> None:
    fbf = fresh.arms["psm2"].jaw
    assert fbf.limits == pytest.approx((math.radians(-40), math.radians(80)))
    assert fbf.servo_jp(math.radians(100)) == pytest.approx(math.radians(80))
    pch = fresh.arms["psm1"].jaw
    assert pch.servo_jp(0.5) == 0.0
    assert pch.measured_jp().value == 0.0


def test_fault_hooks(fresh: SimBackend) -> None:
    arm, psm = fresh.arms["psm1"], fresh.psm("psm1")
    psm.inject_fault("fault")
    assert arm.operating_state().value.state is OperatingState.FAULT
    held = arm.setpoint_cp().value
    assert arm.servo_cp(held.with_position(held.position + 0.01)) is held
    psm.clear_faults()

    psm.inject_fault("stale")
    stamp = arm.measured_cp().stamp
    advance(fresh, 0.2)
    assert arm.measured_cp().stamp == stamp
    psm.clear_faults()

    psm.inject_fault("freeze")
    before = psm.true_pose
    goal = arm.measured_cp().value
    arm.servo_cp(goal.with_position(goal.position + np.array([0.0, 0.0, 0.01])))
    advance(fresh, 0.2)
    assert psm.true_pose.distance_to(before) == 0.0
    assert arm.measured_cp().stamp >= fresh.clock.now() - fresh.world.control_period - 1e-9
    with pytest.raises(ValueError, match="unknown fault"):
        psm.inject_fault("explode")


def test_measured_js_has_six_joints(scene: SimBackend) -> None:
    js = scene.arms["psm1"].measured_js().value
    assert js.shape == (6,)
    assert 0.05 < js[2] < 0.2  # insertion depth from the RCM, metres


def test_esu_keep_alive_watchdog(fresh: SimBackend) -> None:
    esu = fresh.energy_unit
    esu.on(EnergyMode.CUT)
    for _ in range(5):  # refreshed every 100 ms: stays on
        advance(fresh, 0.1)
        esu.keep_alive()
    assert esu.state().value.on
    advance(fresh, 0.25)  # refreshes stop at 0.5 s: off by itself 0.2 s later
    assert not esu.state().value.on
    interval = fresh.ground_truth.energy_intervals[-1]
    assert interval.end_reason == "keep-alive timeout"
    assert interval.end is not None
    assert interval.end - interval.start == pytest.approx(0.7, abs=0.005)


def test_esu_pedal_and_fault(fresh: SimBackend) -> None:
    esu = fresh.esu
    esu.pedal_pressed = True
    assert fresh.energy_unit.state().value.pedal_pressed
    assert esu.delivering
    assert not esu.state().value.on
    esu.pedal_pressed = False
    esu.inject_fault("relay stuck")
    esu.on(EnergyMode.COAG)
    assert not esu.state().value.on
    assert esu.state().value.fault == "relay stuck"
    assert [i.source for i in esu.intervals] == ["pedal"]
    esu.off()
    esu.off()  # safe to repeat


def test_clock_steps_physics(fresh: SimBackend) -> None:
    t0 = fresh.clock.now()
    q0 = fresh.world.data.qpos.copy()
    fresh.clock.sleep_until(t0 + 0.1)
    assert fresh.clock.now() >= t0 + 0.1 - 1e-9
    assert fresh.clock.now() < t0 + 0.1 + fresh.world.control_period
    assert not np.array_equal(q0, fresh.world.data.qpos)
    t1 = fresh.clock.now()
    fresh.clock.sleep_until(t0)  # in the past: returns at once
    assert fresh.clock.now() == t1


def test_tool_pose_composes_with_base(scene: SimBackend) -> None:
    psm = scene.psm("psm2")
    world = psm.base_in_world @ psm.true_pose
    assert isinstance(world, Pose)
    assert world.distance_to(psm.true_pose_world) < 1e-12


def _grasped_and_pulled(backend: SimBackend, distance: float = 0.010) -> np.ndarray:
    """Grasp mid-sac and pull ``distance`` across, away from the boundary (world -y)."""
    grasp_at(backend, grasp_target(backend))
    assert backend.ground_truth.grasped_vertices
    direction = np.array([0.0, -1.0, 0.0])
    pull(backend, direction, distance)
    return direction


def _world_load(backend: SimBackend) -> np.ndarray:
    """The FBF's measured_cf force, turned from its base frame into the world's."""
    arm = backend.arms["psm2"]
    return np.asarray(backend.world.fbf.base_in_world.rotation @ arm.measured_cf().value.force)


def test_measured_cf_is_the_grasped_tissues_pull_on_the_jaws(fresh: SimBackend) -> None:
    # nothing held: the reading is the sensor's noise alone
    noise = fresh.world.config.arms["psm2"].force_noise
    assert np.abs(_world_load(fresh)).max() < 5 * noise
    direction = _grasped_and_pulled(fresh)
    load = _world_load(fresh)
    # the attached sac pulls the jaws back, against the pull, as the grasp equalities carry it
    assert -load @ direction > 0.1
    assert load == pytest.approx(fresh.world.grasp_load(), abs=5 * noise)
    assert np.linalg.norm(fresh.world.grasp_load()) == pytest.approx(
        fresh.world.grasp_tension, rel=0.05)
    assert (fresh.arms["psm2"].measured_cf().value.torque == 0.0).all()  # not modelled


def test_the_load_reads_the_last_step_when_an_attachment_was_cut_since(
        fresh: SimBackend) -> None:
    """A cut between steps moves the grasp equalities' constraint rows; a read before the next
    step raised "constraint rows are not laid out as expected" (a probe reading the load each
    tick on builtin seed 182; ``feel_traction`` lifting at its first tick after a set-up's
    cuts)."""
    _grasped_and_pulled(fresh)
    before = fresh.world.grasp_load()
    for k in np.flatnonzero(fresh.world.anatomy.firm):  # the neck's equalities come first
        fresh.world.cut_attachment(int(k))
    assert fresh.world.grasp_load() == pytest.approx(before)
    advance(fresh, 0.5)
    assert np.isfinite(fresh.world.grasp_load()).all()


def test_a_freed_sac_pulls_back_with_its_drag_alone(fresh: SimBackend) -> None:
    direction = _grasped_and_pulled(fresh)
    held = -_world_load(fresh) @ direction
    for k in range(len(fresh.world.attached)):
        fresh.world.cut_attachment(k)
    advance(fresh, 0.5)
    free = -_world_load(fresh) @ direction
    assert held > 0.1
    assert free < 0.05


def test_reading_forces_never_changes_the_course() -> None:
    """measured_cf draws its noise from a generator of its own."""
    def final_vertices(read: bool) -> np.ndarray:
        with create(seed=4) as backend:
            grasp_at(backend, grasp_target(backend))
            for _ in range(20):
                if read:
                    backend.arms["psm2"].measured_cf()
                    backend.arms["psm1"].measured_cf()
                advance(backend, 0.02)
            return backend.world.vertex_positions()

    assert np.array_equal(final_vertices(True), final_vertices(False))
