"""``traction_check``: tug the grasped gallbladder; an edge that follows is free, one that stays
is held."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import numpy as np
import pytest

from executive.supervisor import RunState
from executive.testing import Rig, make_scene
from perception.scene import Scene
from skills.conditions import Separated, SeparatedParams
from skills.traction_check import TRACTION_KEY, boundary_shift
from tests.skills.kit import (
    LATENCY,
    LiveScenes,
    camera_tip,
    end_of,
    one_skill_tree,
    preempted_tree,
    rig_with,
    run,
    safe_stops,
    stale,
)

START_Z = 0.095
TUG = {"arm": "psm2", "distance": "3 mm", "speed": "5 mm/s"}


def edge(follows: float) -> Callable[[float, Rig | None], Scene]:
    """A boundary that moves ``follows`` of what the forceps has been pulled (0: held, 1: free)."""

    def build(t: float, rig: Rig | None) -> Scene:
        scene = make_scene(t, shape="curved", n_points=40, latency=LATENCY)
        pulled = 0.0 if rig is None else START_Z - float(camera_tip(rig, "psm2")[2])
        moved = scene.boundary_points + np.array([0.0, 0.0, -follows * pulled])
        return dataclasses.replace(scene, boundary_points=moved)

    return build


def holding(tree: str, scenes: LiveScenes) -> Rig:
    rig = rig_with(tree, scenes)
    rig.arms["psm2"].jaw.holding_tissue = True
    return rig


def verdict(rig: Rig) -> dict[str, object]:
    value = rig.runtime.blackboard.read(TRACTION_KEY)
    assert isinstance(value, dict)
    return value


def test_an_edge_that_follows_the_tug_is_free_and_the_forceps_returns() -> None:
    rig = run(holding(one_skill_tree("traction_check", TUG), LiveScenes(edge(0.9))))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    detail = end_of(rig)["detail"]
    assert detail.startswith("free: the edge followed (the boundary's 10th-percentile shift 2.")
    assert "for a 3.0 mm tug" in detail
    # it tugged 3 mm, then went back: the tension is left as it was found
    deepest = START_Z - min(goal.position[2] for goal in rig.arms["psm2"].servo_goals)
    assert abs(deepest - 0.003) < 1e-6
    assert abs(START_Z - camera_tip(rig, "psm2")[2]) < 3e-4
    tug = verdict(rig)
    assert tug["free"] is True
    assert 0.8 <= float(tug["fraction"]) <= 1.0  # type: ignore[arg-type]


def test_an_edge_that_stays_is_held() -> None:
    rig = run(holding(one_skill_tree("traction_check", TUG), LiveScenes(edge(0.15))))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("held: the edge stayed (the boundary's 10th-percentile "
                                            "shift 0.")
    assert verdict(rig)["free"] is False
    assert abs(START_Z - camera_tip(rig, "psm2")[2]) < 3e-4  # back where it started


def test_the_threshold_is_free_fraction_of_the_tug() -> None:
    short = run(holding(one_skill_tree("traction_check", TUG), LiveScenes(edge(0.3))))
    assert short.state is RunState.FAILED  # 30 % < 40 %
    lenient = run(holding(one_skill_tree("traction_check", {**TUG, "free_fraction": 0.25}),
                          LiveScenes(edge(0.3))))
    assert lenient.state is RunState.SUCCEEDED


def part_held(t: float, rig: Rig | None) -> Scene:
    """The boundary's far 70 % follows the tug; the 30 % beside the forceps is held."""
    scene = make_scene(t, shape="curved", n_points=40, latency=LATENCY)
    pulled = 0.0 if rig is None else START_Z - float(camera_tip(rig, "psm2")[2])
    moved = scene.boundary_points.copy()
    moved[12:, 2] -= pulled
    return dataclasses.replace(scene, boundary_points=moved)


def test_an_edge_held_in_one_place_is_held_though_most_of_it_followed() -> None:
    """Twin seed 31: with two attachments left beside the forceps the rest of the sac moved
    almost as a free one (median 1.92 mm for 3 mm; free 2.29 mm)."""
    rig = run(holding(one_skill_tree("traction_check", TUG), LiveScenes(part_held)))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("held")
    median = run(holding(one_skill_tree("traction_check", {**TUG, "quantile": 0.5}),
                         LiveScenes(part_held)))
    assert median.state is RunState.SUCCEEDED  # what the median would have called it


def test_a_boundary_gone_after_the_tug_is_no_verdict() -> None:
    def vanishes(t: float, rig: Rig | None) -> Scene:
        scene = edge(1.0)(t, rig)
        pulled = 0.0 if rig is None else START_Z - float(camera_tip(rig, "psm2")[2])
        if pulled > 0.002:
            return dataclasses.replace(scene, boundary_points=np.zeros((0, 3)))
        return scene

    rig = run(holding(one_skill_tree("traction_check", TUG), LiveScenes(vanishes)))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"] == ("traction not measured: no whole boundary measured within "
                                     "2.0 s of the tug (0 boundary points)")
    assert verdict(rig)["free"] is False


@pytest.mark.parametrize(("quality", "why"), [
    ({"carried_boundary_points": 12}, "12 boundary points carried, not measured"),
    ({"occluded_contour_fraction": 0.2}, "20 % of the contour hidden by instruments"),
])
def test_scenes_that_do_not_measure_the_whole_boundary_do_not_count(
        quality: dict[str, object], why: str) -> None:
    """A carried point stays where it was seen: in the twin a tug measured on them read
    0.01 mm while the sac moved 1-4 mm (seed 31)."""

    def after_the_tug(t: float, rig: Rig | None) -> Scene:
        scene = edge(1.0)(t, rig)
        pulled = 0.0 if rig is None else START_Z - float(camera_tip(rig, "psm2")[2])
        if pulled > 0.002:
            return dataclasses.replace(scene, quality=dataclasses.replace(scene.quality,
                                                                          **quality))
        return scene

    rig = run(holding(one_skill_tree("traction_check", TUG), LiveScenes(after_the_tug)))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].endswith(f"of the tug ({why})")
    assert abs(START_Z - camera_tip(rig, "psm2")[2]) < 3e-4  # back where it started


def test_a_grasp_lost_during_the_tug_fails_at_once() -> None:
    rig = holding(one_skill_tree("traction_check", TUG), LiveScenes(edge(1.0))).start()
    rig.tick(5)
    rig.arms["psm2"].jaw.holding_tissue = False
    rig.tick_until(lambda r: r.state.terminal, max_ticks=20)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("grasp lost during the traction check")
    assert rig.arms["psm2"].commands[-1].kind == "hold"


def test_a_stale_scene_fails_without_moving() -> None:
    rig = run(holding(one_skill_tree("traction_check", TUG), LiveScenes(stale(1.0))))
    assert rig.state is RunState.FAILED
    assert "stale" in end_of(rig)["detail"]
    assert not rig.arms["psm2"].servo_goals


def test_preempted_mid_tug_runs_its_safe_stop() -> None:
    rig = run(holding(preempted_tree("traction_check", {**TUG, "speed": "1 mm/s"}, after="0.8 s"),
                      LiveScenes(edge(1.0))))
    assert end_of(rig)["reason"] == "preempted"
    assert safe_stops(rig)[0]["arms"] == ["psm2"]
    assert rig.arms["psm2"].commands[-1].kind == "hold"


def test_boundary_shift_is_the_median_nearest_distance() -> None:
    line = np.column_stack([np.linspace(0, 0.03, 31), np.zeros(31), np.full(31, 0.1)])
    assert boundary_shift(line, line) == 0.0
    assert abs(boundary_shift(line, line + [0.0, 0.002, 0.0]) - 0.002) < 1e-12
    # sliding along itself is no shift: the test sees the edge move off its line, not along it
    assert boundary_shift(line, line[5:] - [0.004, 0.0, 0.0]) < 1e-12
    half = np.vstack([line[:15], line[15:] + [0.0, 0.003, 0.0]])
    assert boundary_shift(line, half, 0.1) == 0.0  # the held part
    assert abs(boundary_shift(line, half, 0.9) - 0.003) < 1e-12


def separated_tree() -> str:
    """A traction check, then ``separated`` reading its verdict."""
    root = {"sequence": {"name": "s", "children": [
        {"force_success": {"child": {"timeout": {"duration": "30 s", "child": {
            "skill": "traction_check", "name": "under_test", "params": TUG}}}}},
        {"condition": "separated", "name": "gone",
         "params": {"min_points": 5, "frames": 1, "traction_key": TRACTION_KEY}},
    ]}}
    return json.dumps({"name": "t", "version": 1, "root": root})


def test_separated_reads_a_free_tug_as_separation_though_the_edge_is_still_seen() -> None:
    free = run(holding(separated_tree(), LiveScenes(edge(1.0))))
    assert free.state is RunState.SUCCEEDED, free.supervisor.reason
    held = run(holding(separated_tree(), LiveScenes(edge(0.0))))
    assert held.state is RunState.FAILED
    after = Separated(SeparatedParams(min_points=5, frames=1, traction_key=TRACTION_KEY))
    result = after.check(held.runtime)
    assert not result.ok
    assert "the last tug found it held (0.0 of the tug)" in result.reason


def test_separated_without_a_traction_verdict_says_so() -> None:
    rig = rig_with(one_skill_tree("hold", {"arm": "psm2", "duration": "0.1 s"}))
    rig.start()
    rig.tick(2)
    result = Separated(SeparatedParams(traction_key=TRACTION_KEY)).check(rig.runtime)
    assert not result.ok
    assert "no traction verdict under 'traction' yet" in result.reason
