"""``wait_for_scene``: succeeds on a fresh Scene with enough points; commands nothing."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from executive.supervisor import RunState
from executive.testing import make_scene
from tests.skills.kit import LATENCY, LiveScenes, end_of, rig_with, run, safe_stops, stale


def tree(params: dict[str, object], timeout: str = "2 s") -> str:
    leaf = {"skill": "wait_for_scene", "name": "under_test", "params": params}
    return json.dumps({"name": "t", "version": 1,
                       "root": {"timeout": {"duration": timeout, "child": leaf}}})


def test_succeeds_at_once_on_a_fresh_scene_with_enough_points() -> None:
    rig = run(rig_with(tree({"min_points": 5})))
    assert rig.state is RunState.SUCCEEDED
    assert end_of(rig)["detail"].endswith("with 20 boundary points")
    assert not rig.arms["psm1"].servo_goals
    assert not rig.arms["psm2"].servo_goals
    assert not rig.arms["psm2"].jaw.commands


def test_waits_through_stale_scenes_until_perception_is_back() -> None:
    scenes = LiveScenes(stale(1.0))
    rig = rig_with(tree({"min_points": 5}), scenes).start()
    rig.tick(5)
    assert rig.state is RunState.RUNNING
    scenes.build = lambda t, r: make_scene(t, latency=LATENCY)
    rig.tick_until(lambda r: r.state.terminal, max_ticks=3)
    assert rig.state is RunState.SUCCEEDED


def test_new_waits_for_a_scene_captured_after_the_start() -> None:
    frozen = make_scene(0.0, latency=0.0)
    scenes = LiveScenes(lambda t, r: frozen if t < 0.25 else make_scene(t, latency=LATENCY))
    rig = run(rig_with(tree({"new": True, "max_age": "1 s"}), scenes))
    assert rig.state is RunState.SUCCEEDED
    assert end_of(rig)["detail"].startswith("Scene")
    assert rig.clock.now() >= 0.3


def test_a_timeout_reports_what_it_was_waiting_for() -> None:
    scenes = LiveScenes(lambda t, r: dataclasses.replace(
        make_scene(t, latency=LATENCY), boundary_points=np.zeros((0, 3))))
    rig = run(rig_with(tree({"min_points": 5}, timeout="0.5 s"), scenes))
    assert rig.state is RunState.FAILED
    end = end_of(rig)
    assert end["reason"] == "preempted"
    assert end["detail"] == "waiting: 0 boundary points < 5"
    assert len(safe_stops(rig)) == 1
    assert safe_stops(rig)[0]["arms"] == []
