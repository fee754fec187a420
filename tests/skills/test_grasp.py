"""``grasp`` and ``release``: open, close, verify the hold from the jaw; let go."""

from __future__ import annotations

import json
import math

import pytest

from executive.supervisor import RunState
from skills.grasp import GRASP_MISSES_KEY, GraspParams, grasp_misses
from skills.jaw import JawReading, grasp_lost, holds_tissue
from tests.skills.kit import (
    LiveScenes,
    end_of,
    one_skill_tree,
    preempted_tree,
    rig_with,
    run,
    safe_stops,
    stale,
)

GRASP = {"arm": "psm2", "open_angle": "60 deg", "close_angle": "0 deg", "settle": "0.5 s"}


def test_grasp_opens_closes_and_verifies_the_hold() -> None:
    rig = rig_with(one_skill_tree("grasp", GRASP))
    rig.arms["psm2"].jaw.holding_tissue = True
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    angles = [c.angle for c in rig.arms["psm2"].jaw.commands]
    assert angles[0] == pytest.approx(math.radians(60))
    assert angles[-1] == pytest.approx(0.0)
    assert end_of(rig)["detail"].startswith("holding tissue: jaw 0.0°, effort 0.400")


def test_grasp_fails_when_nothing_is_held() -> None:
    rig = run(rig_with(one_skill_tree("grasp", GRASP)))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("nothing held: jaw 0.0°, effort 0.000")


def test_hold_verdict_from_a_jaw_stopped_by_tissue_or_from_effort() -> None:
    stopped = JawReading(math.radians(20), 0.0, 0.0)  # the twin: stops at the hold angle
    squeezing = JawReading(0.0, 0.4, 0.0)  # the fake: effort shows
    empty = JawReading(0.0, 0.0, 0.0)
    assert holds_tissue(stopped, 0.0, math.radians(10), 0.1)
    assert holds_tissue(squeezing, 0.0, math.radians(10), 0.1)
    assert not holds_tissue(empty, 0.0, math.radians(10), 0.1)
    assert grasp_lost(empty, math.radians(5), 0.1)
    assert not grasp_lost(stopped, math.radians(5), 0.1)


def test_grasp_params_must_open_wider_than_they_close() -> None:
    with pytest.raises(ValueError, match="must exceed"):
        GraspParams.model_validate({"arm": "psm2", "open_angle": 0.1, "close_angle": 0.0})


def test_grasp_does_not_need_a_fresh_scene() -> None:
    # The hold is the jaw's to tell; the tree's guards decide whether the grasp may run.
    rig = rig_with(one_skill_tree("grasp", GRASP), LiveScenes(stale(2.0)))
    rig.arms["psm2"].jaw.holding_tissue = True
    run(rig)
    assert rig.state is RunState.SUCCEEDED


def test_grasp_fails_on_stale_jaw_measurements() -> None:
    rig = rig_with(one_skill_tree("grasp", GRASP))
    rig.arms["psm2"].jaw.frozen_at = 0.0  # the CRTK stream stalled
    rig.tick(1)
    rig.clock.advance(0.5)
    run(rig)
    assert rig.state is RunState.FAILED
    assert "jaw measurements are" in end_of(rig)["detail"]


def test_grasp_times_out_safely() -> None:
    rig = run(rig_with(one_skill_tree("grasp", {**GRASP, "settle": "3 s"}, timeout="1 s")))
    assert rig.state is RunState.FAILED
    assert rig.named("timeout.expired")
    assert end_of(rig)["reason"] == "preempted"
    assert len(safe_stops(rig)) == 1


def test_grasp_preempted_runs_its_safe_stop() -> None:
    rig = run(rig_with(preempted_tree("grasp", {**GRASP, "settle": "2 s"})))
    assert end_of(rig)["reason"] == "preempted"
    assert safe_stops(rig)[0]["arms"] == ["psm2"]
    assert rig.arms["psm2"].commands[-1].kind == "hold"


RELEASE = {"arm": "psm2", "open_angle": "60 deg"}


def test_release_opens_until_the_jaw_measures_open() -> None:
    rig = rig_with(one_skill_tree("release", RELEASE))
    rig.arms["psm2"].jaw.holding_tissue = True
    run(rig)
    assert rig.state is RunState.SUCCEEDED
    assert rig.arms["psm2"].jaw.angle == pytest.approx(math.radians(60))
    assert end_of(rig)["detail"].startswith("released: jaw 60.0°")


def test_release_fails_on_a_jaw_limit_refusal() -> None:
    rig = run(rig_with(one_skill_tree("release", {"arm": "psm2", "open_angle": "85 deg"})))
    assert rig.state is RunState.FAILED
    assert "outside the tool's limits" in end_of(rig)["detail"]


def test_release_works_without_perception_and_times_out_when_the_jaw_is_stuck() -> None:
    rig = rig_with(one_skill_tree("release", RELEASE, timeout="0.5 s"), LiveScenes(stale(2.0)))
    rig.arms["psm2"].jaw.accepting = False  # a jaw that does not move
    run(rig)
    assert rig.state is RunState.FAILED
    assert rig.named("timeout.expired")
    assert len(safe_stops(rig)) == 1


def test_release_preempted_runs_its_safe_stop() -> None:
    rig = rig_with(preempted_tree("release", RELEASE))
    rig.arms["psm2"].jaw.accepting = False
    run(rig)
    assert end_of(rig)["reason"] == "preempted"
    assert len(safe_stops(rig)) == 1


def retried_grasps(attempts: int) -> str:
    """``grasp`` under a retry whose recovery opens the jaws again."""
    return json.dumps({"name": "t", "version": 1, "root": {"retry": {
        "attempts": attempts,
        "recovery": {"timeout": {"duration": "5 s", "child": {
            "skill": "release", "params": {"arm": "psm2", "open_angle": "60 deg"}}}},
        "child": {"timeout": {"duration": "5 s", "child": {
            "skill": "grasp", "name": "under_test", "params": GRASP}}}}}})


def test_each_grasp_counts_the_bites_that_held_nothing_in_a_row() -> None:
    rig = run(rig_with(retried_grasps(3)))
    assert rig.state is RunState.FAILED
    assert rig.runtime.blackboard.read(GRASP_MISSES_KEY) == {"psm2": 3}
    assert grasp_misses(rig.runtime.blackboard, "psm2") == 3
    assert grasp_misses(rig.runtime.blackboard, "psm1") == 0


def test_a_hold_resets_the_count() -> None:
    rig = rig_with(retried_grasps(3))
    jaw = rig.arms["psm2"].jaw
    rig.runner.on_tick = lambda _r: setattr(  # tissue between the jaws from the second bite on
        jaw, "holding_tissue", len(rig.named("node.end")) >= 2)
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert rig.runtime.blackboard.read(GRASP_MISSES_KEY) == {"psm2": 0}


def test_without_a_grasp_in_the_tree_nothing_was_missed() -> None:
    rig = run(rig_with(one_skill_tree("release", {"arm": "psm2"})))
    assert grasp_misses(rig.runtime.blackboard, "psm2") == 0
