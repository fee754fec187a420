"""The default runner monitors (executive.monitors) on the test kit's fakes, and their wiring.

The twin tests (test_guards_twin.py) break each monitor in a real run; these pin the rules at
their edges (the limit itself, stale residuals, missing attributes) and how ``Session.create``
installs them, quickly.
"""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from executive.config import RunConfig
from executive.monitors import (
    DEFAULT_MAX_DISAGREEMENT,
    SafetySettings,
    arm_fault,
    arm_health,
    default_monitors,
    vision_kinematics,
)
from executive.recorder import read_events
from executive.session import Session
from executive.supervisor import RunState
from executive.testing.harness import Rig

WAIT = """
name: wait
version: 1
root:
  skill: wait
  params: {duration: 1 s}
"""


@pytest.fixture
def rig() -> Rig:
    rig = Rig.from_yaml(WAIT)
    rig.start().tick(3)  # a few Scenes: each correction has measured its residual
    return rig


def test_the_residual_limit_is_8_mm_and_the_trip_names_the_arm_and_values(rig: Rig) -> None:
    monitor = vision_kinematics()
    correction = rig.runtime.visual["psm2"]
    now = rig.clock.now()
    correction.last_residual, correction.last_residual_stamp = np.array([0.0, 0.0079, 0.0]), now
    assert monitor(rig.runtime).ok  # just inside the limit
    correction.last_residual = np.array([0.006, 0.0, -0.006])  # 8.5 mm
    correction.last_residual_stamp = now + 0.1
    assert monitor(rig.runtime).ok  # one Scene over the limit: not yet
    correction.last_residual_stamp = now + 0.2  # the next measured Scene is over it too
    result = monitor(rig.runtime)
    assert not result.ok
    assert result.reason.startswith("psm2: tracked tip 8.5 mm from the kinematic tip > 8.0 mm "
                                    "in 2 consecutive Scenes")
    assert result.values["arm"] == "psm2"
    assert result.values["disagreement_mm"] == pytest.approx(8.485, abs=1e-3)
    assert result.values["limit_mm"] == 8.0
    assert result.values["residual_mm"] == [6.0, 0.0, -6.0]


def test_only_fresh_residuals_count(rig: Rig) -> None:
    monitor = vision_kinematics(max_age=0.3, min_scenes=1)
    correction = rig.runtime.visual["psm1"]
    correction.last_residual = np.array([0.02, 0.0, 0.0])
    correction.last_residual_stamp = rig.clock.now() - 0.31  # no longer measured
    assert monitor(rig.runtime).ok
    correction.last_residual_stamp = rig.clock.now() - 0.29
    assert not monitor(rig.runtime).ok


def test_a_one_scene_outlier_does_not_trip_a_persistent_disagreement_does(rig: Rig) -> None:
    """Twin seed 10: one keypoint lifted 16 mm off in one Scene faulted the run."""
    monitor = vision_kinematics()
    correction = rig.runtime.visual["psm1"]
    now = rig.clock.now()
    for k, residual in enumerate(([0.0, 0.0, -0.016], [0.003, 0.0, 0.0],  # outlier, then fine
                                  [0.0, 0.0, -0.016], [0.003, 0.0, 0.0])):
        correction.last_residual = np.array(residual)
        correction.last_residual_stamp = now + 0.1 * (k + 1)
        assert monitor(rig.runtime).ok, k
    for k in range(2):  # then two Scenes in a row over the limit
        correction.last_residual = np.array([0.0, 0.0, -0.016])
        correction.last_residual_stamp = now + 0.5 + 0.1 * k
        result = monitor(rig.runtime)
    assert not result.ok
    assert result.values["arm"] == "psm1"


def test_no_measurement_is_no_evidence(rig: Rig) -> None:
    monitor = vision_kinematics()
    # A correction that never measured, one with a non-finite residual, and an object without
    # the attributes at all (an older VisualCorrection): none of them trips.
    rig.runtime.visual["psm1"].last_residual = None
    rig.runtime.visual["psm2"].last_residual = np.array([np.nan, 0.0, 0.0])
    rig.runtime.visual["psm2"].last_residual_stamp = rig.clock.now()
    assert monitor(rig.runtime).ok
    rig.runtime.visual["psm3"] = types.SimpleNamespace()  # type: ignore[assignment]
    assert monitor(rig.runtime).ok


def test_the_fake_scenes_residuals_are_measured_and_small(rig: Rig) -> None:
    # The rig's Scenes track each tool where it is: the residual is measured, and near zero.
    for correction in rig.runtime.visual.values():
        assert correction.last_residual is not None
        assert float(np.linalg.norm(correction.last_residual)) < 1e-3
    assert vision_kinematics()(rig.runtime).ok


def test_arm_health_trips_on_fault_and_on_stale_kinematics(rig: Rig) -> None:
    monitor = arm_health(0.1)
    assert monitor(rig.runtime).ok
    rig.arms["psm1"].freeze()
    rig.clock.advance(0.1)
    assert monitor(rig.runtime).ok  # 100 ms is still fresh
    rig.clock.advance(0.05)
    result = monitor(rig.runtime)
    assert not result.ok
    assert result.values["arm"] == "psm1"
    assert result.reason == "psm1 kinematics 150 ms old > 100 ms"
    assert arm_health(None)(rig.runtime).ok  # staleness not checked
    rig.arms["psm2"].fault()
    for check in (arm_fault, arm_health(None), monitor):
        result = check(rig.runtime)
        assert not result.ok, check
        assert result.reason == "psm2 reports FAULT", check


def test_a_monitor_trip_in_a_run_is_a_latched_fault_with_energy_off() -> None:
    rig = Rig.from_yaml(WAIT, monitors=default_monitors(SafetySettings()))
    rig.start().tick(2)
    rig.arms["psm2"].fault()
    rig.tick()
    assert rig.state is RunState.FAULTED
    (trip,) = rig.named("monitor.trip")
    assert trip["monitor"] == "arm_health"
    assert trip["values"]["arm"] == "psm2"
    assert not rig.energy_unit.is_on


def test_settings_switch_monitors_off_and_validate() -> None:
    assert [n for n, _ in default_monitors(SafetySettings())] == ["arm_health",
                                                                  "vision_kinematics"]
    assert default_monitors(SafetySettings(monitors=False)) == []
    only = SafetySettings.model_validate({"arm_health": {"enabled": False}})
    assert [n for n, _ in default_monitors(only)] == ["vision_kinematics"]
    config = RunConfig.model_validate(
        {"safety": {"vision_kinematics": {"max_disagreement": "6 mm"}}})
    assert config.safety.vision_kinematics.max_disagreement == pytest.approx(0.006)
    assert RunConfig().safety.vision_kinematics.max_disagreement == DEFAULT_MAX_DISAGREEMENT
    with pytest.raises(ValidationError, match="max_disagrement"):
        RunConfig.model_validate({"safety": {"vision_kinematics": {"max_disagrement": 0.01}}})
    with pytest.raises(ValidationError):
        RunConfig.model_validate({"safety": {"arm_health": {"max_kinematic_age": "-1 ms"}}})


def _session(tmp_path: Path, config: RunConfig, **kwargs: object) -> Session:
    tmp_path.mkdir(parents=True, exist_ok=True)
    tree = tmp_path / "wait.yaml"
    tree.write_text(WAIT)
    return Session.create(tree, config, out=tmp_path / "run", **kwargs)  # type: ignore[arg-type]


def test_every_session_installs_the_default_monitors(tmp_path: Path) -> None:
    config = RunConfig.model_validate({"backend": {"type": "fake"}, "autonomy": "full"})
    session = _session(tmp_path, config)
    assert [n for n, _ in session.runner.monitors] == ["arm_health", "vision_kinematics"]
    assert session.run() is RunState.SUCCEEDED  # they do not trip on a healthy run
    (start,) = [e for e in read_events(tmp_path / "run").events if e["event"] == "run.start"]
    assert start["monitors"] == ["arm_health", "vision_kinematics"]


def test_the_run_config_switches_them_off_and_a_callers_monitor_replaces_its_namesake(
        tmp_path: Path) -> None:
    off = RunConfig.model_validate({"backend": {"type": "fake"}, "safety": {"monitors": False}})
    session = _session(tmp_path / "a", off)
    assert session.runner.monitors == []
    session.run()

    def mine(runtime: object) -> object:
        raise AssertionError("not called: the session is not run")

    config = RunConfig.model_validate({"backend": {"type": "fake"}})
    session = _session(tmp_path / "b", config, monitors=[("arm_health", mine)])
    assert [n for n, _ in session.runner.monitors] == ["vision_kinematics", "arm_health"]
    assert session.runner.monitors[1][1] is mine
    session.backend.close()
    session.recorder.close()
