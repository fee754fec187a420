"""``approach``: along the tool axis onto the Scene's target, with visual correction."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from executive.geometry import Pose
from executive.supervisor import RunState
from executive.testing import Rig, make_scene
from perception.scene import Scene
from tests.skills.kit import (
    LATENCY,
    LiveScenes,
    camera_tip,
    end_of,
    last_command_is_hold,
    one_skill_tree,
    preempted_tree,
    rig_with,
    run,
    safe_stops,
    stale,
)

GRASP = {"arm": "psm2", "target": "grasp_point", "along": "+z", "speed": "5 mm/s"}
BIAS = {"psm2": Pose.from_translation([0.003, 0.0, 0.0])}  # 3 mm kinematic error


def grasp_point() -> np.ndarray:
    point = make_scene(0.0, shape="curved").grasp_point
    assert point is not None
    return np.asarray(point)


def test_approach_reaches_the_grasp_point_with_the_true_tip_despite_bias() -> None:
    rig = run(rig_with(one_skill_tree("approach", GRASP), bias=BIAS))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert np.linalg.norm(camera_tip(rig, "psm2") - grasp_point()) < 0.0008
    assert rig.runtime.visual["psm2"].state.converged
    assert last_command_is_hold(rig, "psm2")


def test_approach_without_visual_correction_misses_by_the_bias() -> None:
    rig = run(rig_with(one_skill_tree("approach", GRASP), bias=BIAS, visual_correction=False))
    assert rig.state is RunState.SUCCEEDED
    miss = np.linalg.norm(camera_tip(rig, "psm2") - grasp_point())
    assert 0.0025 < miss < 0.0035  # the paper's ablation: kinematics alone land off by the bias


def test_approach_ends_with_a_motion_along_the_approach_axis() -> None:
    rig = run(rig_with(one_skill_tree("approach", GRASP)))
    goal = grasp_point()
    sent = [e["sent"].position for e in rig.named("motion.command")
            if e.get("kind") == "servo_cp"]
    final_stretch = [p for p in sent if p[2] > 0.0955]  # after leaving the start depth
    assert final_stretch
    lateral = [float(np.linalg.norm(p[:2] - goal[:2])) for p in final_stretch]
    assert max(lateral) <= 0.0015  # on the +z line through the goal (line tolerance + a step)


def test_approach_offset_goes_past_the_target_along_the_axis() -> None:
    rig = run(rig_with(one_skill_tree("approach", {**GRASP, "offset": "1 mm"})))
    assert rig.state is RunState.SUCCEEDED
    assert np.allclose(camera_tip(rig, "psm2"), grasp_point() + [0, 0, 0.001], atol=6e-4)


def test_approach_boundary_start() -> None:
    params = {"arm": "psm1", "target": "boundary_start", "along": "+z"}
    rig = run(rig_with(one_skill_tree("approach", params)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    first = make_scene(0.0, shape="curved").boundary_points[0]
    assert np.linalg.norm(camera_tip(rig, "psm1") - first) < 6e-4


def _start_hidden_by_the_hook(t: float, rig: Rig | None) -> Scene:
    """Once the hook is within 5 mm of the boundary's start, it hides its first point and
    the Scene's order puts another piece, 20 mm away, first (twin seed 43)."""
    scene = make_scene(t, shape="curved", latency=LATENCY)
    points = scene.boundary_points
    if rig is None or np.linalg.norm(camera_tip(rig, "psm1") - points[0]) > 0.005:
        return scene
    far = np.column_stack([np.linspace(-0.04, -0.03, 11), np.full(11, 0.02), np.full(11, 0.1)])
    return dataclasses.replace(scene, boundary_points=np.vstack([far, points[1:]]))


def test_approach_boundary_start_stays_on_its_piece_when_the_start_jumps() -> None:
    params = {"arm": "psm1", "target": "boundary_start", "along": "+z", "speed": "5 mm/s"}
    plain = run(rig_with(one_skill_tree("approach", params), LiveScenes(_start_hidden_by_the_hook)))
    assert plain.state is RunState.FAILED
    assert end_of(plain)["detail"].startswith("target unstable: boundary_start jumped")
    rig = run(rig_with(one_skill_tree("approach", {**params, "stay_on_piece": True}),
                       LiveScenes(_start_hidden_by_the_hook)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    points = make_scene(0.0, shape="curved").boundary_points
    assert np.linalg.norm(camera_tip(rig, "psm1") - points[1]) < 6e-4  # the nearest left of it


def _start_gone_near_the_hook(t: float, rig: Rig | None) -> Scene:
    """Within 3 mm of the start the hook hides all the boundary there is (builtin twin seed
    178, fossa: a short stretch left clear of the forceps)."""
    scene = make_scene(t, shape="curved", latency=LATENCY)
    if rig is None or np.linalg.norm(camera_tip(rig, "psm1") - scene.boundary_points[0]) > 0.003:
        return scene
    return dataclasses.replace(scene, boundary_points=scene.boundary_points[:0])


def test_approach_boundary_start_keeps_a_start_the_hook_hides_for_a_while() -> None:
    params = {"arm": "psm1", "target": "boundary_start", "along": "+z", "speed": "5 mm/s"}
    plain = run(rig_with(one_skill_tree("approach", params), LiveScenes(_start_gone_near_the_hook)))
    assert plain.state is RunState.FAILED
    assert end_of(plain)["detail"].startswith("no target: boundary_start")
    kept = run(rig_with(one_skill_tree("approach", {**params, "stay_on_piece": True}),
                        LiveScenes(_start_gone_near_the_hook)))
    assert kept.state is RunState.SUCCEEDED, kept.supervisor.reason
    start = make_scene(0.0, shape="curved").boundary_points[0]
    assert np.linalg.norm(camera_tip(kept, "psm1") - start) < 6e-4
    # not for ever: at 2 mm/s the last 3 mm take 15 Scenes, over max_rejected's 10
    gone = run(rig_with(one_skill_tree("approach", {**params, "stay_on_piece": True,
                                                    "speed": "2 mm/s"}),
                        LiveScenes(_start_gone_near_the_hook)))
    assert gone.state is RunState.FAILED
    assert end_of(gone)["detail"].startswith("no target: boundary_start")


def test_approach_fails_without_a_target() -> None:
    scenes = LiveScenes(lambda t, rig: dataclasses.replace(
        make_scene(t, shape="curved", latency=LATENCY), grasp_point=None,
        errors=("grasp point: no skeleton",)))
    rig = run(rig_with(one_skill_tree("approach", GRASP), scenes))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"] == "no target: grasp_point (grasp point: no skeleton)"


def test_approach_fails_when_the_instrument_track_is_lost() -> None:
    rig = run(rig_with(one_skill_tree("approach", GRASP), LiveScenes(tips=False)))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("lost track: fbf")


def test_approach_fails_on_a_workspace_breach_before_moving() -> None:
    scenes = LiveScenes(lambda t, rig: make_scene(t, centre=(0.07, 0.0, 0.1), latency=LATENCY))
    rig = run(rig_with(one_skill_tree("approach", GRASP), scenes))
    assert rig.state is RunState.FAILED
    assert "TargetRefused" in end_of(rig)["detail"]
    assert "outside the workspace" in end_of(rig)["detail"]
    assert {c.kind for c in rig.arms["psm2"].commands} <= {"hold"}  # nothing moved


def test_approach_fails_on_a_stale_scene() -> None:
    rig = run(rig_with(one_skill_tree("approach", GRASP), LiveScenes(stale(1.0))))
    assert rig.state is RunState.FAILED
    assert "stale" in end_of(rig)["detail"]


def test_approach_times_out_safely() -> None:
    rig = run(rig_with(one_skill_tree("approach", {**GRASP, "speed": "1 mm/s"}, timeout="1 s")))
    assert rig.state is RunState.FAILED
    assert rig.named("timeout.expired")
    assert end_of(rig)["reason"] == "preempted"
    assert len(safe_stops(rig)) == 1
    assert last_command_is_hold(rig, "psm2")


def test_approach_preempted_runs_its_safe_stop() -> None:
    rig = run(rig_with(preempted_tree("approach", GRASP)))
    assert end_of(rig)["reason"] == "preempted"
    assert safe_stops(rig)[0]["arms"] == ["psm2"]
    assert last_command_is_hold(rig, "psm2")


def _flipping(offset: float, *, every_other: bool) -> LiveScenes:
    """Scenes whose grasp point is moved ``offset`` along x: every other frame, or from 0.5 s
    on (an approaching shaft that splits the gallbladder mask moves it that way)."""

    def build(t: float, rig: object) -> object:
        scene = make_scene(t, shape="curved", latency=LATENCY)
        frame = round(t / 0.1)
        moved = frame % 2 == 1 if every_other else t >= 0.5
        if not moved:
            return scene
        return dataclasses.replace(scene, grasp_point=grasp_point() + [offset, 0.0, 0.0])

    return LiveScenes(build)  # type: ignore[arg-type]


def test_approach_is_not_pulled_around_by_a_grasp_point_that_flips_between_frames() -> None:
    # Bug (twin, seed 3): the FBF's shaft split the gallbladder mask, the grasp point flipped
    # ~1 cm between the two halves every frame, and the tip hovered between two approach lines
    # until the timeout. A jump beyond max_target_jump is not followed.
    scenes = _flipping(0.010, every_other=True)
    rig = run(rig_with(one_skill_tree("approach", GRASP), scenes))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert np.linalg.norm(camera_tip(rig, "psm2") - grasp_point()) < 0.0008


def test_approach_fails_when_the_target_stays_jumped() -> None:
    scenes = _flipping(0.010, every_other=False)
    rig = run(rig_with(one_skill_tree("approach", {**GRASP, "speed": "1 mm/s"}), scenes))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("target unstable: grasp_point jumped more than 3.0 mm")
    assert last_command_is_hold(rig, "psm2")


def test_approach_follows_a_target_that_moves_slowly() -> None:
    def build(t: float, rig: object) -> object:  # tissue drifting 2 mm/s along x
        scene = make_scene(t, shape="curved", latency=LATENCY)
        return dataclasses.replace(scene, grasp_point=grasp_point() + [0.002 * t, 0.0, 0.0])

    rig = run(rig_with(one_skill_tree("approach", GRASP), LiveScenes(build)))  # type: ignore[arg-type]
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert camera_tip(rig, "psm2")[0] - grasp_point()[0] > 0.002


# --- jaws and the FBF's tip track (twin, seed 3) ---------------------------------------------
# Bug: the FBF's tracked anchor (Center) lies between the jaws, and perception lifts it from the
# instrument's own pixels, so with the jaws open (the twin starts them at 40°, the retry's
# recovery opens them to 60°) the anchor is not measured and the tip track is lost: every
# approach failed "lost track: fbf tip track lost". The grasp is now approached with the jaws
# closed, the jaws open on the approach line a few millimetres short of the goal, and the rest
# is descended on the converged bias estimate, bounded by ``blind_travel``.

OPEN = 1.0  # rad: the anchor is hidden above ~0.2 rad


class JawHidesAnchor(LiveScenes):
    """The rig's Scenes, without the FBF whenever its jaws are open (as in the twin)."""

    def __call__(self, now: float) -> object:  # type: ignore[override]
        scene = super().__call__(now)
        if self.rig is not None and self.rig.arms["psm2"].jaw.angle > 0.2:
            instruments = {k: v for k, v in scene.instruments.items() if k != "fbf"}
            scene = dataclasses.replace(scene, instruments=instruments)
        return scene


CLOSED_THEN_OPEN = {**GRASP, "jaw": 0.0, "open_jaw": OPEN, "open_within": "5 mm",
                    "blind_travel": "8 mm", "acquire_time": "1 s"}


def _open_jaws_first(rig: object) -> object:
    rig.arms["psm2"].jaw.servo_jp(OPEN)  # type: ignore[attr-defined]
    return rig


def _jaw_when_tip_moved(rig: object) -> list[float]:
    return [c.angle for c in rig.arms["psm2"].jaw.commands]  # type: ignore[attr-defined]


def test_approach_closes_the_jaws_waits_for_the_track_opens_near_the_goal_and_lands() -> None:
    rig = rig_with(one_skill_tree("approach", CLOSED_THEN_OPEN), JawHidesAnchor(), bias=BIAS)
    _open_jaws_first(rig)
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert np.linalg.norm(camera_tip(rig, "psm2") - grasp_point()) < 0.0008  # not off by bias
    assert rig.arms["psm2"].jaw.angle == OPEN
    assert set(_jaw_when_tip_moved(rig)) == {OPEN, 0.0}
    assert rig.runtime.visual["psm2"].state.converged


def test_the_jaws_open_only_on_the_approach_line_within_open_within() -> None:
    rig = rig_with(one_skill_tree("approach", CLOSED_THEN_OPEN), JawHidesAnchor(), bias=BIAS)
    opened_at: list[float] = []
    rig.start()

    def opened(r: object) -> bool:
        if not opened_at and rig.arms["psm2"].jaw.angle > 0.2:
            opened_at.append(float(np.linalg.norm(camera_tip(rig, "psm2") - grasp_point())))
        return bool(rig.state.terminal)

    rig.tick_until(opened, max_ticks=1500)
    assert rig.state is RunState.SUCCEEDED
    assert opened_at
    assert 0.004 < opened_at[0] <= 0.0055


def test_a_lost_track_still_fails_at_once_without_blind_travel() -> None:
    params = {**CLOSED_THEN_OPEN, "blind_travel": 0.0}
    rig = run(rig_with(one_skill_tree("approach", params), JawHidesAnchor(), bias=BIAS))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"] == "lost track: fbf is not tracked in the Scene"
    assert rig.arms["psm2"].jaw.angle == OPEN


def test_blind_travel_is_bounded_by_the_goal_distance() -> None:
    params = {**CLOSED_THEN_OPEN, "blind_travel": "3 mm"}
    rig = run(rig_with(one_skill_tree("approach", params), JawHidesAnchor(), bias=BIAS))
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("lost track: fbf is not tracked in the Scene; the goal is ")
    assert "blind_travel 3.0 mm" in detail


def test_blind_travel_needs_a_converged_bias() -> None:
    # Jaws open from the start: the anchor was never measured, the bias never converged.
    params = {**GRASP, "jaw": OPEN, "blind_travel": "8 mm"}
    rig = rig_with(one_skill_tree("approach", params), JawHidesAnchor(), bias=BIAS)
    _open_jaws_first(rig)
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"] == ("lost track: fbf is not tracked in the Scene; the bias "
                                     "estimate has not converged, so no blind travel")
    assert {c.kind for c in rig.arms["psm2"].commands} <= {"hold"}  # nothing moved


def test_acquire_time_bounds_the_wait_for_the_track() -> None:
    rig = rig_with(one_skill_tree("approach", {**GRASP, "acquire_time": "0.5 s"}),
                   LiveScenes(tips=False))
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("lost track: fbf")
    assert {c.kind for c in rig.arms["psm2"].commands} <= {"hold"}  # held while it waited


def test_without_acquire_time_closing_jaws_do_not_save_a_lost_track() -> None:
    params = {**CLOSED_THEN_OPEN, "acquire_time": 0.0}
    rig = rig_with(one_skill_tree("approach", params), JawHidesAnchor(), bias=BIAS)
    _open_jaws_first(rig)
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("lost track: fbf")


# Bug (twin, seed 3): the approaching forceps covers more and more of the gallbladder, and the
# Scene's grasp point (from the visible mask) drifted 9 mm with it in sub-3 mm steps, until
# the approach gave up "target unstable". Nothing moves the tissue before the grasp: latch.

def _drifting(rate: float) -> LiveScenes:
    def build(t: float, rig: object) -> object:
        scene = make_scene(t, shape="curved", latency=LATENCY)
        return dataclasses.replace(scene, grasp_point=grasp_point() + [rate * t, 0.0, 0.0])

    return LiveScenes(build)  # type: ignore[arg-type]


def test_a_latched_target_is_not_dragged_along_by_a_drifting_grasp_point() -> None:
    params = {**GRASP, "target_mode": "latch", "latch_frames": 3}
    rig = run(rig_with(one_skill_tree("approach", params), _drifting(0.002)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    # the median of the Scenes at 0, 0.08 and 0.18 s: 0.16 mm along x, not the drift's mm
    assert np.linalg.norm(camera_tip(rig, "psm2") - grasp_point()) < 0.0008


def test_a_latching_approach_holds_until_it_has_its_frames() -> None:
    params = {**GRASP, "target_mode": "latch", "latch_frames": 5}
    rig = rig_with(one_skill_tree("approach", params))
    rig.start()
    rig.tick_until(lambda r: len(r.arms["psm2"].commands) >= 3, max_ticks=50)
    assert {c.kind for c in rig.arms["psm2"].commands[:3]} == {"hold"}


def test_blind_travel_is_measured_from_the_true_tip_when_the_track_is_lost_from_the_start() -> None:
    # Bug (twin, seed 4): with the track lost from the first tick, the blind-travel origin was
    # the *kinematic* start, off by the whole bias from the true tip and goal it is compared with.
    import json

    def leaf(name: str, skill: str, params: dict[str, object]) -> dict[str, object]:
        return {"timeout": {"duration": "20 s", "child": {
            "skill": skill, "name": name, "params": params}}}

    tree = json.dumps({"name": "t", "version": 1, "root": {"sequence": {"name": "s", "children": [
        leaf("above", "approach", {**GRASP, "offset": "-5 mm", "jaw": 0.0}),
        leaf("open", "release", {"arm": "psm2", "open_angle": OPEN}),
        leaf("under_test", "approach", {**GRASP, "jaw": OPEN, "blind_travel": "5.3 mm"}),
    ]}}})
    rig = run(rig_with(tree, JawHidesAnchor(), bias=BIAS))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert np.linalg.norm(camera_tip(rig, "psm2") - grasp_point()) < 0.0008


def test_the_approach_line_starts_at_most_a_standoff_before_the_goal() -> None:
    """A hook turned 60° off the normal: the nearest point of the unbounded line through the
    goal lies far aside (twin seed 96: out of the camera's view); with a standoff the tip goes
    straight to the point that far up the line, then along it."""
    from skills.approach import waypoint_on_line

    goal = np.array([0.0, 0.0, 0.1])
    axis = np.array([np.sin(np.radians(60.0)), 0.0, np.cos(np.radians(60.0))])  # into the goal
    tip = np.array([0.0, 0.0, 0.06])  # 40 mm above the goal, straight over it
    unbounded = waypoint_on_line(tip, goal, axis, 0.001)
    assert np.linalg.norm(unbounded[:2] - goal[:2]) > 0.015  # 17 mm aside
    bounded = waypoint_on_line(tip, goal, axis, 0.001, standoff=0.01)
    assert np.allclose(bounded, goal - 0.01 * axis)
    # on the line within the standoff, the next waypoint is the goal: the last stretch is along it
    assert np.allclose(waypoint_on_line(goal - 0.006 * axis, goal, axis, 0.001, 0.01), goal)
    # a standoff longer than the way back changes nothing
    assert np.allclose(waypoint_on_line(tip, goal, axis, 0.001, standoff=1.0), unbounded)


def test_approach_with_a_standoff_reaches_its_goal_along_the_axis() -> None:
    rig = run(rig_with(one_skill_tree("approach", {**GRASP, "standoff": "3 mm"})))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert np.linalg.norm(camera_tip(rig, "psm2") - grasp_point()) < 0.0008


def bite_and_retry(approach: dict[str, object]) -> str:
    """As the main tree grasps: approach and grasp, retried after lifting off with open jaws."""
    return json.dumps({"name": "t", "version": 1, "root": {"retry": {
        "attempts": 3,
        "recovery": {"sequence": {"children": [
            {"timeout": {"duration": "5 s", "child": {
                "skill": "release", "params": {"arm": "psm2", "open_angle": "60 deg"}}}},
            {"timeout": {"duration": "5 s", "child": {
                "skill": "retract", "params": {"arm": "psm2", "distance": "5 mm",
                                               "along": "-z"}}}}]}},
        "child": {"sequence": {"children": [
            {"timeout": {"duration": "20 s", "child": {
                "skill": "approach", "name": "under_test", "params": approach}}},
            {"timeout": {"duration": "5 s", "child": {
                "skill": "grasp", "params": {"arm": "psm2"}}}}]}}}}})


def shallow_sac(rig: Rig, depth: float) -> None:
    """Tissue between the jaws only ``depth`` past the Scene's grasp point: what the twin's
    seed 160 showed (the jaws closed 2.6 mm above the sac's vertices, 0.1 mm out of reach)."""
    jaw = rig.arms["psm2"].jaw
    reach = grasp_point()[2] + depth
    rig.runner.on_tick = lambda _r: setattr(
        jaw, "holding_tissue", bool(camera_tip(rig, "psm2")[2] >= reach - 2e-4))


def test_a_bite_that_held_nothing_is_retried_deeper_until_it_holds() -> None:
    rig = rig_with(bite_and_retry({**GRASP, "deeper_per_miss": "1 mm", "max_deeper": "2 mm"}))
    shallow_sac(rig, 0.0015)
    run(rig, max_ticks=3000)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    details = [e["detail"] for e in rig.named("node.end")
               if str(e["node"]).endswith("under_test")]
    assert len(details) == 3
    assert "deeper" not in details[0]
    assert details[1].endswith("1.0 mm deeper after bites that held nothing")
    assert details[2].endswith("2.0 mm deeper after bites that held nothing")
    assert camera_tip(rig, "psm2")[2] == pytest.approx(grasp_point()[2] + 0.002, abs=6e-4)


def test_the_same_bite_misses_again_without_deeper_per_miss() -> None:
    rig = rig_with(bite_and_retry(GRASP))
    shallow_sac(rig, 0.0015)
    run(rig, max_ticks=3000)
    assert rig.state is RunState.FAILED
    assert rig.runtime.blackboard.read("grasp_misses") == {"psm2": 3}


def test_deeper_per_miss_is_capped() -> None:
    rig = rig_with(one_skill_tree("approach", {**GRASP, "deeper_per_miss": "2 mm",
                                               "max_deeper": "3 mm"}))
    board = rig.runtime.blackboard
    board.declare("grasp_misses")
    board.write("grasp_misses", {"psm2": 4}, "test")  # four misses: 8 mm, capped at 3
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert np.allclose(camera_tip(rig, "psm2"), grasp_point() + [0, 0, 0.003], atol=6e-4)
