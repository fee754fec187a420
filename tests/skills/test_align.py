"""``align``: rate-limited rotation onto the surface frame, tip held; failures with reasons."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from executive.supervisor import RunState
from executive.testing import make_scene
from skills.align import Align
from skills.frames import DISSECT_MAPPING, GRASP_MAPPING, rotation_angle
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


def test_align_forceps_parallel_within_rate_and_tolerance_tip_held() -> None:
    params = {"arm": "psm2", "role": "grasp", "max_rate": "15 deg/s", "tolerance": "2 deg"}
    rig = run(rig_with(one_skill_tree("align", params)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    frame = make_scene(0.0, shape="curved").surface_frame
    assert frame is not None
    final = rig.drivers["psm2"].measured_cp_camera().value
    assert rotation_angle(final.rotation, GRASP_MAPPING.tool_rotation(frame)) <= math.radians(2)
    assert np.allclose(final.position, [-0.01, 0.0, 0.095], atol=1e-9)  # position held
    sent = [e["sent"] for e in rig.named("motion.command") if e.get("kind") == "servo_cp"]
    steps = [rotation_angle(a.rotation, b.rotation) for a, b in itertools.pairwise(sent)]
    assert max(steps) <= math.radians(15.0) * 0.1 + 1e-6  # 15 deg/s at 10 Hz
    assert len(sent) >= 70  # ~120 degrees at 1.5 degrees per tick
    assert "aligned (grasp" in end_of(rig)["detail"]
    assert last_command_is_hold(rig, "psm2")


def test_align_hook_orthogonal_with_the_dissect_mapping() -> None:
    rig = run(rig_with(one_skill_tree("align", {"arm": "psm1", "role": "dissect"})))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    frame = make_scene(0.0, shape="curved").surface_frame
    assert frame is not None
    final = rig.drivers["psm1"].measured_cp_camera().value
    assert rotation_angle(final.rotation, DISSECT_MAPPING.tool_rotation(frame)) <= math.radians(
        2)


def test_align_with_an_explicit_mapping() -> None:
    params = {"arm": "psm1", "role": "dissect", "tool_x": "-primary", "tool_y": "+secondary",
              "tool_z": "-normal"}
    rig = run(rig_with(one_skill_tree("align", params)))
    assert rig.state is RunState.SUCCEEDED
    z = rig.drivers["psm1"].measured_cp_camera().value.rotation[:, 2]
    assert np.allclose(z, [0.0, 0.0, 1.0], atol=0.04)  # -normal: away from the camera


def test_align_params_refuse_a_partial_or_left_handed_mapping() -> None:
    with pytest.raises(ValueError, match="all of tool_x"):
        Align.Params.model_validate({"arm": "psm1", "role": "grasp", "tool_x": "+normal"})
    with pytest.raises(ValueError, match="left-handed"):
        Align.Params.model_validate({"arm": "psm1", "role": "grasp", "tool_x": "+normal",
                                     "tool_y": "+primary", "tool_z": "-secondary"})


def test_align_fails_without_a_surface_frame() -> None:
    scenes = LiveScenes(lambda t, rig: dataclasses.replace(
        make_scene(t, latency=0.02), surface_frame=None, errors=("pca: too few points",)))
    rig = run(rig_with(one_skill_tree("align", {"arm": "psm2", "role": "grasp"}), scenes))
    assert rig.state is RunState.FAILED
    assert "no surface frame" in end_of(rig)["detail"]
    assert "too few points" in end_of(rig)["detail"]


def test_align_fails_on_a_stale_scene() -> None:
    rig = run(rig_with(one_skill_tree("align", {"arm": "psm2", "role": "grasp"}),
                       LiveScenes(stale(1.0))))
    assert rig.state is RunState.FAILED
    assert "stale" in end_of(rig)["detail"]
    assert not rig.arms["psm2"].servo_goals


def test_align_times_out_under_its_timeout_and_is_safely_stopped() -> None:
    params = {"arm": "psm2", "role": "grasp", "max_rate": "5 deg/s"}
    rig = run(rig_with(one_skill_tree("align", params, timeout="1 s")))
    assert rig.state is RunState.FAILED
    assert rig.named("timeout.expired")
    assert end_of(rig)["reason"] == "preempted"
    assert len(safe_stops(rig)) == 1
    assert last_command_is_hold(rig, "psm2")


def test_align_preempted_runs_its_safe_stop() -> None:
    rig = run(rig_with(preempted_tree("align", {"arm": "psm2", "role": "grasp"})))
    assert rig.state is RunState.SUCCEEDED
    assert end_of(rig)["reason"] == "preempted"
    assert safe_stops(rig)[0]["arms"] == ["psm2"]
    assert last_command_is_hold(rig, "psm2")
