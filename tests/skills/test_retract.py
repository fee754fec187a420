"""``retract``: a relative motion along a tool axis, in kinematics alone."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from executive.geometry import Pose
from executive.motion import MotionLimits, WorkspaceEnvelope
from executive.supervisor import RunState
from tests.skills.kit import (
    LiveScenes,
    end_of,
    last_command_is_hold,
    one_skill_tree,
    preempted_tree,
    rig_with,
    run,
    safe_stops,
    stale,
)

RETRACT = {"arm": "psm1", "distance": "5 mm", "along": "-z", "speed": "10 mm/s"}


def test_retract_moves_the_distance_along_the_tool_axis() -> None:
    rig = run(rig_with(one_skill_tree("retract", RETRACT)))
    assert rig.state is RunState.SUCCEEDED
    tip = rig.drivers["psm1"].measured_cp_camera().value.position
    assert np.allclose(tip, [0.01, 0.0, 0.090], atol=5e-4)  # -z of an upright tool: up
    assert end_of(rig)["detail"] == "retracted 5.0 mm along -z"
    assert last_command_is_hold(rig, "psm1")


def test_retract_needs_no_perception_and_ignores_the_bias() -> None:
    # A recovery must work when perception does not: stale Scenes, a biased arm.
    rig = rig_with(one_skill_tree("retract", RETRACT), LiveScenes(stale(5.0)),
                   bias={"psm1": Pose.from_translation([0.003, 0.0, 0.0])})
    start = rig.drivers["psm1"].measured_cp_camera().value.position
    run(rig)
    assert rig.state is RunState.SUCCEEDED
    moved = rig.drivers["psm1"].measured_cp_camera().value.position - start
    assert np.allclose(moved, [0.0, 0.0, -0.005], atol=5e-4)


def test_retract_fails_at_once_when_the_goal_leaves_the_workspace() -> None:
    small = MotionLimits(workspace=WorkspaceEnvelope(min_xyz=(-0.03, -0.03, 0.04),
                                                     max_xyz=(0.03, 0.03, 0.16)))
    params = {**RETRACT, "distance": "30 mm", "along": "+x"}
    rig = run(rig_with(one_skill_tree("retract", params), motion_limits=small))
    assert rig.state is RunState.FAILED
    assert "outside the workspace" in end_of(rig)["detail"]
    assert not rig.arms["psm1"].servo_goals


def test_with_a_minimum_a_retract_stops_at_the_workspaces_edge_and_says_so() -> None:
    """Builtin twin seed 134: the final lift of the forceps after a successful dissection was
    refused 0.8 mm short of the envelope, and the run failed."""
    small = MotionLimits(workspace=WorkspaceEnvelope(min_xyz=(-0.03, -0.03, 0.04),
                                                     max_xyz=(0.03, 0.03, 0.16)))
    params = {**RETRACT, "distance": "30 mm", "along": "+x", "min_distance": "5 mm"}
    rig = run(rig_with(one_skill_tree("retract", params), motion_limits=small))
    assert rig.state is RunState.SUCCEEDED
    tip = rig.drivers["psm1"].measured_cp_camera().value.position
    # 0.5 mm short of the face (EDGE_MARGIN), within the 0.5 mm tolerance of that goal
    assert 0.0289 <= tip[0] < 0.03, "just inside the envelope's edge"
    assert end_of(rig)["detail"] == ("retracted 19.5 mm along +x (of 30.0 mm: the "
                                     "workspace's edge)")


SMALL = MotionLimits(workspace=WorkspaceEnvelope(min_xyz=(-0.03, -0.03, 0.04),
                                                 max_xyz=(0.03, 0.03, 0.16)))
#: kinematics read 3 mm short of the true tip along camera +x, the lift's direction
BIASED = {"psm1": Pose.from_translation([-0.003, 0.0, 0.0])}


def _after_the_bias_converged(params: dict[str, str], guarded: bool = False) -> str:
    """Wait a second (the rig's Scenes converge the bias estimate), then retract; with
    ``guarded``, under the workspace guard the main tree runs everything under."""
    retract: dict[str, Any] = {"timeout": {"duration": "30 s", "child": {
        "skill": "retract", "name": "under_test", "params": params}}}
    if guarded:
        retract = {"guard": {"conditions": [{"condition": "in_workspace",
                                             "params": {"arm": "psm1"}}], "child": retract}}
    return json.dumps({"name": "t", "version": 1, "root": {"sequence": {"children": [
        {"skill": "wait", "name": "settle", "params": {"duration": "1 s"}}, retract]}}})


def test_a_retract_whose_true_tip_would_leave_the_workspace_fails_at_once() -> None:
    """Builtin twin seed 198 (eighteenth session): the driver admitted a 10 mm lift of the
    forceps by its kinematic goal, and on the way the tip the workspace guard reads
    (kinematics + estimated bias) crossed the envelope's near plane and ended the run."""
    params = {**RETRACT, "distance": "18 mm", "along": "+x"}  # kinematics end at 28 mm of 30
    rig = run(rig_with(_after_the_bias_converged(params), bias=BIASED, motion_limits=SMALL))
    assert rig.runtime.visual["psm1"].state.converged
    assert rig.state is RunState.FAILED
    assert "(kinematics + estimated bias), outside the workspace" in end_of(rig)["detail"]
    assert not rig.arms["psm1"].servo_goals


def test_with_a_minimum_a_retract_keeps_the_true_tip_inside_the_workspace() -> None:
    params = {**RETRACT, "distance": "30 mm", "along": "+x", "min_distance": "5 mm"}
    rig = run(rig_with(_after_the_bias_converged(params, guarded=True), bias=BIASED,
                       motion_limits=SMALL))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason  # the guard never tripped
    correction = rig.runtime.visual["psm1"]
    assert correction.true_tip().position[0] < 0.03
    assert rig.drivers["psm1"].measured_cp_camera().value.position[0] < 0.0275
    assert "(of 30.0 mm: the workspace's edge)" in end_of(rig)["detail"]


def test_a_retract_the_workspace_admits_less_than_its_minimum_of_fails_at_once() -> None:
    small = MotionLimits(workspace=WorkspaceEnvelope(min_xyz=(-0.03, -0.03, 0.04),
                                                     max_xyz=(0.03, 0.03, 0.16)))
    params = {**RETRACT, "distance": "30 mm", "along": "+x", "min_distance": "25 mm"}
    rig = run(rig_with(one_skill_tree("retract", params), motion_limits=small))
    assert rig.state is RunState.FAILED
    assert "admits 19.5 mm along +x, under min_distance 25.0 mm" in end_of(rig)["detail"]
    assert not rig.arms["psm1"].servo_goals


def test_retract_times_out_safely() -> None:
    params = {**RETRACT, "speed": "1 mm/s"}
    rig = run(rig_with(one_skill_tree("retract", params, timeout="1 s")))
    assert rig.state is RunState.FAILED
    assert rig.named("timeout.expired")
    assert len(safe_stops(rig)) == 1
    assert last_command_is_hold(rig, "psm1")


def test_retract_preempted_runs_its_safe_stop() -> None:
    rig = run(rig_with(preempted_tree("retract", {**RETRACT, "speed": "1 mm/s"})))
    assert end_of(rig)["reason"] == "preempted"
    assert safe_stops(rig)[0]["arms"] == ["psm1"]
    assert last_command_is_hold(rig, "psm1")
