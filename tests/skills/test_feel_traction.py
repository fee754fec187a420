"""``feel_traction``: tug the held sac in steps and read the forceps' load; a sac that pulls back
harder the farther it goes is held, one that pulls back with its drag alone is free."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable

import numpy as np
import pytest
from pydantic import ValidationError

from executive.devices.interfaces import Wrench
from executive.geometry import Pose
from executive.motion import MotionLimits, WorkspaceEnvelope
from executive.supervisor import RunState
from executive.testing import Rig
from executive.testing.harness import RIG_REGISTRATIONS
from perception.scene import Scene
from skills.conditions import Separated, SeparatedParams
from skills.dissection_map import DissectionMap
from skills.feel_traction import FeelTractionParams, load_verdict
from skills.traction_check import TRACTION_KEY
from tests.skills.kit import (
    LiveScenes,
    camera_tip,
    end_of,
    one_skill_tree,
    preempted_tree,
    rig_with,
    run,
    safe_stops,
)
from tests.skills.test_dissection_skills import (
    BOUNDARY,
    PROJECTION,
    SHAPE,
    boundary_here,
    with_map,
)
from tests.skills.test_expose_map import HALF_CUT, Sac, deepest_tug
from tests.skills.test_traction_check import verdict

FEEL = {"arm": "psm2", "speed": "5 mm/s"}
STEP = 0.002


def drag(d: float) -> float:
    """The sac's drag on the liver, N, after ``d`` metres of tug: the rest load (-15 mN: the
    pulled sac springs back toward the forceps) reverses and builds up over the first step,
    then stays (as the twin's free sacs did, docs/skills.md)."""
    return -0.015 + 0.045 * min(max(d, 0.0) / STEP, 1.0)


def tissue(rig: Rig, resist: Callable[[float], float]) -> None:
    """Give the forceps a load: ``resist(d)`` newtons against the tug after ``d`` metres of it
    along the tool's -z axis from where it stands now (base frame, as the arm reports it)."""
    arm = rig.arms["psm2"]
    start = arm.true_cp()
    axis = start.rotation @ np.array([0.0, 0.0, -1.0])

    def load(pose: Pose) -> Wrench:
        d = float((pose.position - start.position) @ axis)
        return Wrench(-resist(d) * axis, np.zeros(3))

    arm.load = load


def feeling(resist: Callable[[float], float], params: dict[str, object] | None = None,
            tree: str | None = None, scenes: LiveScenes | None = None, **options: object) -> Rig:
    rig = rig_with(tree or one_skill_tree("feel_traction", params or FEEL), scenes, **options)
    rig.arms["psm2"].jaw.holding_tissue = True
    tissue(rig, resist)
    return rig


def test_a_sac_that_pulls_back_with_its_drag_alone_is_free_and_the_forceps_returns() -> None:
    rig = feeling(drag)
    start = camera_tip(rig, "psm2")
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    detail = end_of(rig)["detail"]
    assert detail.startswith("free: nothing pulls back (the load rose 0.000 N over a 16 mm tug, "
                             "0.0 mN/mm over its last 6 mm")
    # the whole tug, in 2 mm steps, then back: the tension is left as it was found
    assert abs(deepest_tug(rig, start) - 0.016) < 1e-6
    assert float(np.linalg.norm(camera_tip(rig, "psm2") - start)) < 3e-4
    felt = verdict(rig)
    assert felt["free"] is True
    assert felt["by"] == "load"
    loads = felt["loads_n"]
    assert isinstance(loads, list)
    assert len(loads) == 9
    assert loads[0] == pytest.approx(-0.015, abs=1e-4)  # the first step's drag reversal
    assert loads[1:] == pytest.approx([0.03] * 8, abs=1e-4)


def stretch_then_slide(d: float) -> float:
    """A freed sac whose far part rests on the liver: past the drag it stretches, 30 mN over
    the next 6 mm, and then slides (builtin twin 153: 49 → 76 mN by 8 mm, then 76-77)."""
    return drag(d) + 0.030 * min(max(d - STEP, 0.0) / 0.006, 1.0)


def stretch_then_give(d: float) -> float:
    """As 136 read in the twin (31, 93, 117, 124 mN, then down to 96 by 16 mm): it stretches,
    then slides and its drag falls off."""
    over = max(d - STEP, 0.0)
    return drag(d) + 0.030 * min(over / 0.004, 1.0) - 4.0 * max(over - 0.006, 0.0)  # 4 mN/mm


@pytest.mark.parametrize("resist", [stretch_then_slide, stretch_then_give])
def test_a_freed_sac_that_stretches_before_it_slides_is_free(
        resist: Callable[[float], float]) -> None:
    """The twelfth session's rule judged the whole tug, and these read not free (136, 153):
    the load levels off by the end of the tug, where a hold's keeps rising."""
    rig = run(feeling(resist))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    felt = verdict(rig)
    assert felt["free"] is True
    assert float(felt["stiffness_n_per_m"]) < 2.0  # type: ignore[arg-type]


def test_a_sac_held_by_a_taut_link_is_held_and_the_tug_stops_there() -> None:
    """A link beside the forceps, taut: 0.1 N/mm and more in the twin."""
    rig = feeling(lambda d: drag(d) + 20.0 * max(d - STEP, 0.0))  # 20 mN/mm past the drag
    start = camera_tip(rig, "psm2")
    run(rig)
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("not free: it pulls back more the farther it goes, held or "
                             "stretching (the load rose 0.120 N over a 8 mm tug")
    assert verdict(rig)["free"] is False
    # no further than the 0.1 N rise, and back
    assert abs(deepest_tug(rig, start) - 0.008) < 1e-6
    assert float(np.linalg.norm(camera_tip(rig, "psm2") - start)) < 3e-4


def test_a_soft_hold_is_told_by_its_stiffness_at_the_end_of_the_tug() -> None:
    """The firm neck 40 mm and more away pulls back through the whole elastic sac: 2-7 mN/mm in
    the twin (seed 6 along the pull: 2.5 over the last 6 mm of 16), a rise that stays under the
    rise threshold."""
    rig = run(feeling(lambda d: drag(d) + 2.2 * max(d - STEP, 0.0)))
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("not free: it pulls back more the farther it goes, held or "
                             "stretching (the load rose 0.031 N over a 16 mm tug, "
                             "2.2 mN/mm over its last 6 mm")
    felt = verdict(rig)
    assert felt["stiffness_n_per_m"] == pytest.approx(2.2, abs=1e-3)


def test_a_load_past_max_load_stops_at_once() -> None:
    rig = feeling(lambda d: 0.5)
    start = camera_tip(rig, "psm2")
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("not free: it pulls back more the farther it goes")
    assert verdict(rig)["loads_n"] == [0.5]
    # nothing tugged: the start was the only station
    assert all(float(np.linalg.norm(RIG_REGISTRATIONS["psm2"].inverse().apply(g.position)
                                    - start)) < 3e-4 for g in rig.arms["psm2"].servo_goals)


def envelope_from(near_z: float) -> MotionLimits:
    """The rig's forceps stands at camera z 95 mm and tugs toward the camera: an envelope whose
    near plane is ``near_z`` takes the stations down to it and refuses the next."""
    return MotionLimits(workspace=WorkspaceEnvelope(min_xyz=(-0.06, -0.06, near_z),
                                                    max_xyz=(0.06, 0.06, 0.16)))


@pytest.mark.parametrize(("stiffness", "verdict_starts"), [
    (0.0, "free: nothing pulls back (the load rose 0.000 N over a 10 mm tug"),
    (2.5, "not free: it pulls back more the farther it goes, held or stretching (the load rose "
          "0.020 N over a 10 mm tug"),
])
def test_a_tug_the_workspace_ends_is_judged_on_the_stations_reached(
        stiffness: float, verdict_starts: str) -> None:
    rig = run(feeling(lambda d: drag(d) + stiffness * max(d - STEP, 0.0),
                      motion_limits=envelope_from(0.0845)))  # 10 mm taken, 12 refused
    detail = end_of(rig)["detail"]
    assert detail.startswith(verdict_starts), detail
    assert detail.endswith("; the workspace ended the tug at 10 mm")


def test_a_tug_the_workspace_ends_before_its_tail_is_not_judged() -> None:
    rig = run(feeling(drag, motion_limits=envelope_from(0.0885)))  # 6 mm taken, 8 refused
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("traction not felt: the tug stopped at 6 mm"), detail
    assert verdict(rig)["free"] is None


@pytest.mark.parametrize("unsafe", [{"step": 0.006}, {"steps": 9}, {"max_load": 1.5},
                                    {"lift": 0.011}, {"lift_max_load": 1.5}])
def test_the_tug_caps_are_bounded(unsafe: dict[str, float]) -> None:
    """DESIGN §8.6: at most 5 mm a step, 40 mm in all, and a load cap under the tear force."""
    with pytest.raises(ValidationError):
        FeelTractionParams(arm="psm2", **unsafe)  # type: ignore[arg-type]


def test_the_thresholds_are_parameters() -> None:
    lenient = run(feeling(lambda d: drag(d) + 2.2 * max(d - STEP, 0.0),
                          {**FEEL, "held_stiffness": 3.0}))
    assert lenient.state is RunState.SUCCEEDED, lenient.supervisor.reason


def test_load_verdict_waits_for_the_whole_tug_before_calling_it_free() -> None:
    p = FeelTractionParams(arm="psm2")
    distances = [k * STEP for k in range(9)]
    flat = [0.03] * 9
    assert load_verdict(distances[:6], flat[:6], p)[0] is None
    assert load_verdict(distances, flat, p) == (False, 0.0, pytest.approx(0.0, abs=1e-9))
    # the first step's rise is drag, not a hold
    assert load_verdict(distances[:2], [-0.02, 0.03], p)[0] is None


def test_load_verdict_judges_the_end_of_the_tug() -> None:
    """Builtin twin loads (mN) of the thirteenth session's 16 mm tugs."""
    p = FeelTractionParams(arm="psm2")
    distances = [k * STEP for k in range(9)]
    freed_136 = [31, 93, 117, 124, 117, 114, 109, 103, 96]
    freed_153 = [60, 49, 57, 65, 75, 76, 76, 77, 76]
    rising = [60, 49, 57, 65, 75, 80, 85, 90, 95]  # the same start, still rising at the end
    assert load_verdict(distances, [x * 1e-3 for x in freed_136], p)[0] is False
    assert load_verdict(distances, [x * 1e-3 for x in freed_153], p)[0] is False
    assert load_verdict(distances, [x * 1e-3 for x in rising], p)[0] is True
    # a hold rises 0.1 N from the first step long before the tug's end: held there (107)
    held_107 = [171, 188, 206, 232, 297]
    assert load_verdict(distances[:5], [x * 1e-3 for x in held_107], p)[0] is True


def test_the_tail_lies_within_the_tug() -> None:
    with pytest.raises(ValidationError, match="tail"):
        FeelTractionParams(arm="psm2", steps=3, tail=4)


def felt_before(rig: Rig, dissection: DissectionMap, *, free: bool = False) -> Rig:
    """The rig with a felt verdict on its blackboard (held, or ``free``), felt when the map's
    trace was HALF_CUT's, and the map ``dissection`` now."""
    board = rig.runtime.blackboard
    board.declare(TRACTION_KEY)
    board.write(TRACTION_KEY, {"free": free, "by": "load", "rise_n": 0.05,
                               "cut": int(HALF_CUT.cut.shape[0]), "t": 0.0}, "test")
    return with_map(rig, dissection)


def test_a_verdict_stands_until_something_more_is_cut() -> None:
    """Pass after pass the tree asks again; the same sac on the same map feels the same."""
    rig = run(felt_before(feeling(drag), HALF_CUT))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"] == ("felt not free at 0.0 s (the load rose 0.050 N) and nothing "
                                     "has been cut since: not tugged again")
    assert not rig.arms["psm2"].servo_goals  # nothing moved
    free = run(felt_before(feeling(lambda d: 0.5), HALF_CUT, free=True))
    assert free.state is RunState.SUCCEEDED, free.supervisor.reason
    assert end_of(free)["detail"].startswith("felt free at 0.0 s")
    assert not free.arms["psm2"].servo_goals
    more_cut = DissectionMap(BOUNDARY, cut=BOUNDARY[:20])
    assert more_cut.cut.shape[0] > HALF_CUT.cut.shape[0]
    again = run(felt_before(feeling(drag), more_cut))
    assert again.state is RunState.SUCCEEDED, again.supervisor.reason  # felt anew: free
    assert verdict(again)["cut"] == more_cut.cut.shape[0]


def _felt_earlier(rig: Rig, *, t: float, feel: int = 1, free: bool = False) -> Rig:
    """``felt_before`` with the verdict felt at run time ``t`` (the rig starts at 0), as the
    ``feel``-th verdict on HALF_CUT's trace, the map unchanged since."""
    board = rig.runtime.blackboard
    board.declare(TRACTION_KEY)
    board.write(TRACTION_KEY, {"free": free, "by": "load", "rise_n": 0.018,
                               "cut": int(HALF_CUT.cut.shape[0]), "t": t, "feel": feel},
                "test")
    return with_map(rig, HALF_CUT)


AGAIN = {**FEEL, "feel_again": 1, "feel_again_after": "10 s"}


def test_with_feel_again_a_held_verdict_is_felt_once_more_after_a_while() -> None:
    """Builtin seed 199 (eighteenth session): every attachment cut, the feel read 3.4 mN/mm
    along +y against 2.0 (the load rose 0.018 N in all), and the run spent its last 25 passes
    with nothing to cut, each refused a new feel. Nothing cut since, the sac is felt again."""
    rig = run(_felt_earlier(feeling(drag, AGAIN), t=-15.0))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason  # felt anew: free
    assert rig.arms["psm2"].servo_goals
    assert verdict(rig)["feel"] == 2
    assert verdict(rig)["cut"] == HALF_CUT.cut.shape[0]


def test_a_held_verdict_stands_until_feel_again_after_has_passed() -> None:
    rig = run(_felt_earlier(feeling(drag, AGAIN), t=-5.0))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"] == ("felt not free at -5.0 s (the load rose 0.018 N) and "
                                     "nothing has been cut since: not tugged again; felt again "
                                     "from 5.0 s")
    assert not rig.arms["psm2"].servo_goals


def test_feel_again_is_spent_per_cut_trace_and_a_free_verdict_is_never_felt_again() -> None:
    second = run(_felt_earlier(feeling(drag, AGAIN), t=-15.0, feel=2))
    assert second.state is RunState.FAILED
    assert end_of(second)["detail"].endswith("nothing has been cut since: not tugged again")
    assert not second.arms["psm2"].servo_goals
    free = run(_felt_earlier(feeling(drag, AGAIN), t=-15.0, free=True))
    assert free.state is RunState.SUCCEEDED
    assert not free.arms["psm2"].servo_goals
    # without feel_again (the skill's default) a held verdict stands however old
    default = run(_felt_earlier(feeling(drag), t=-100.0))
    assert default.state is RunState.FAILED
    assert not default.arms["psm2"].servo_goals


def test_a_grasp_lost_during_the_tug_fails_at_once() -> None:
    rig = feeling(drag).start()
    rig.tick(25)
    rig.arms["psm2"].jaw.holding_tissue = False
    rig.tick_until(lambda r: r.state.terminal, max_ticks=20)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("grasp lost during the traction test")
    assert rig.arms["psm2"].commands[-1].kind == "hold"


def test_open_jaws_feel_nothing_and_nothing_moves() -> None:
    """Open jaws are not a lost grasp, and their load of zero would read as a free sac
    (builtin twin seed 143: the feel ran after a failed re-grasp left the jaws open)."""
    rig = rig_with(one_skill_tree("feel_traction", FEEL))
    rig.arms["psm2"].jaw.servo_jp(math.radians(60.0))
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("nothing squeezed between the jaws to feel: jaw 60.0°")
    assert not rig.arms["psm2"].servo_goals
    assert TRACTION_KEY not in rig.runtime.blackboard.keys or verdict_or_none(rig) is None


PINCH = 0.003  # lifted less than this, the forceps still pins the sac to the liver


def pinned_until_lifted(rig: Rig) -> np.ndarray:
    """A freed sac pinned under the forceps (builtin ``fossa`` 183: its wrist on the sac with
    1.0-1.3 N): while the forceps stands less than :data:`PINCH` above where it grasped (tool
    +x), the tug stretches the sac against the pinch, 4 mN/mm past the drag; lifted clear, the
    drag alone. Returns the lift's direction (base frame)."""
    arm = rig.arms["psm2"]
    start = arm.true_cp()
    axis = start.rotation @ np.array([0.0, 0.0, -1.0])
    up = start.rotation @ np.array([1.0, 0.0, 0.0])

    def load(pose: Pose) -> Wrench:
        d = float((pose.position - start.position) @ axis)
        lifted = float((pose.position - start.position) @ up)
        pinch = 4.0 * max(d - STEP, 0.0) if lifted < PINCH else 0.0
        return Wrench(-(drag(d) + pinch) * axis, np.zeros(3))

    arm.load = load
    return np.asarray(up)


def highest_lift(rig: Rig, start: np.ndarray, up_camera: np.ndarray) -> float:
    to_camera = RIG_REGISTRATIONS["psm2"].inverse()
    return max(float((to_camera.apply(goal.position) - start) @ up_camera)
               for goal in rig.arms["psm2"].servo_goals)


def test_a_freed_sac_pinned_under_the_forceps_reads_not_free_unless_lifted_first() -> None:
    pinned = feeling(drag)
    pinned_until_lifted(pinned)
    run(pinned)
    assert pinned.state is RunState.FAILED
    assert end_of(pinned)["detail"].startswith("not free")

    rig = feeling(drag, {**FEEL, "lift": "6 mm"})
    up = pinned_until_lifted(rig)
    up_camera = RIG_REGISTRATIONS["psm2"].inverse().rotation @ up
    start = camera_tip(rig, "psm2")
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert verdict(rig)["free"] is True
    assert highest_lift(rig, start, up_camera) == pytest.approx(0.006, abs=1e-6)
    # the tugs ran from the lifted pose, and the forceps ends lowered where it started
    assert abs(deepest_tug(rig, start) - float(np.hypot(0.016, 0.006))) < 1e-6
    assert float(np.linalg.norm(camera_tip(rig, "psm2") - start)) < 3e-4


def test_a_lift_that_pulls_back_past_lift_max_load_stops_and_lowers_at_once() -> None:
    rig = feeling(drag, {**FEEL, "lift": "6 mm"})
    arm = rig.arms["psm2"]
    home = arm.true_cp()
    up = home.rotation @ np.array([1.0, 0.0, 0.0])
    # a taut link under the forceps: 0.2 N per mm of lift, pulling it back down
    arm.load = lambda pose: Wrench(-200.0 * float((pose.position - home.position) @ up) * up,
                                   np.zeros(3))
    up_camera = RIG_REGISTRATIONS["psm2"].inverse().rotation @ up
    start = camera_tip(rig, "psm2")
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("not free: it pulls back 0.8")
    felt = verdict(rig)
    assert felt["free"] is False
    assert felt["along"] == ["lift +x"]
    assert 0.004 <= highest_lift(rig, start, up_camera) < 0.006  # stopped at 0.8 N, not 6 mm
    assert float(np.linalg.norm(camera_tip(rig, "psm2") - start)) < 3e-4


def test_a_lift_the_workspace_refuses_moves_nothing() -> None:
    standing = rig_with(one_skill_tree("feel_traction", FEEL))  # where the forceps stands
    up = standing.arms["psm2"].true_cp().rotation @ np.array([1.0, 0.0, 0.0])
    up_camera = RIG_REGISTRATIONS["psm2"].inverse().rotation @ up
    start = camera_tip(standing, "psm2")
    lifted = start + 0.006 * up_camera
    # an envelope that takes the forceps where it stands and not 6 mm up
    bound = 0.5 * (start + lifted)
    low = np.where(up_camera > 0, -0.2, bound)
    high = np.where(up_camera > 0, bound, 0.2)
    free_axes = np.abs(up_camera) < 1e-9
    low, high = np.where(free_axes, -0.2, low), np.where(free_axes, 0.2, high)
    rig = rig_with(one_skill_tree("feel_traction", {**FEEL, "lift": "6 mm"}),
                   motion_limits=MotionLimits(workspace=WorkspaceEnvelope(
                       min_xyz=tuple(low), max_xyz=tuple(high))))
    rig.arms["psm2"].jaw.holding_tissue = True
    tissue(rig, drag)
    run(rig)
    assert rig.state is RunState.FAILED
    assert "outside the workspace envelope" in end_of(rig)["detail"]
    assert rig.arms["psm2"].servo_goals == []


def test_a_later_direction_the_workspace_refuses_ends_unfelt_and_lowered() -> None:
    """Felt free along the pull from the lift, then +y refused at its first station: no
    verdict, and the forceps goes back down to where it started before the skill ends."""
    limits = MotionLimits(workspace=WorkspaceEnvelope(min_xyz=(-0.06, -0.06, 0.0),
                                                      max_xyz=(0.06, 0.001, 0.16)))
    rig = feeling(drag, {**FEEL, "lift": "6 mm", "then": ["+y"]}, motion_limits=limits)
    start = camera_tip(rig, "psm2")  # (-10, 0, 95) mm; tool +y is camera +y in the rig
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("traction not felt: the tug along +y was refused")
    assert verdict(rig)["free"] is None
    assert float(np.linalg.norm(camera_tip(rig, "psm2") - start)) < 3e-4


def verdict_or_none(rig: Rig) -> object:
    return rig.runtime.blackboard.read(TRACTION_KEY)


def test_preempted_mid_tug_runs_its_safe_stop() -> None:
    rig = feeling(drag, tree=preempted_tree("feel_traction", FEEL, after="2 s"))
    run(rig)
    assert end_of(rig)["reason"] == "preempted"
    assert safe_stops(rig)[0]["arms"] == ["psm2"]
    assert rig.arms["psm2"].commands[-1].kind == "hold"


def felt_then_separated(sac: Callable[[float, Rig | None], Scene]) -> Rig:
    """The sac over the map's uncut stretch, felt, then ``separated`` by the map and the load."""
    root = {"sequence": {"name": "s", "children": [
        {"force_success": {"child": {"timeout": {"duration": "30 s", "child": {
            "skill": "feel_traction", "name": "under_test", "params": FEEL}}}}},
        {"condition": "separated", "name": "gone",
         "params": {"min_points": 3, "frames": 1, "dissected": {},
                    "traction_key": TRACTION_KEY}},
    ]}}
    tree = json.dumps({"name": "t", "version": 1, "root": root})
    return with_map(feeling(drag, tree=tree, scenes=LiveScenes(sac)), HALF_CUT)


def test_separated_takes_a_free_feel_for_the_liver_the_sac_hides() -> None:
    """Builtin twin seeds 133, 136, 143, 145: every attachment cut, the sac over the map's
    uncut stretch, never called separated by sight."""
    rig = felt_then_separated(Sac(follows=0.0))
    by_sight = Separated(SeparatedParams(min_points=3, frames=1, dissected={}))  # type: ignore[arg-type]
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    seen = by_sight.check(rig.runtime)
    assert not seen.ok
    assert "under gallbladder when last seen" in seen.reason


def test_a_free_feel_is_separation_though_the_freed_edge_lies_where_it_was_cut() -> None:
    """Builtin twin seed 152: felt free twice, the freed edge lying where it was attached and
    cut over (106 points), 40 passes and never called separated."""
    sac = Sac(follows=0.0)

    def edge_in_place(t: float, rig: Rig | None) -> Scene:
        scene = sac(t, rig)  # and the cut-over stretch's edge lies where it was attached
        return dataclasses.replace(
            scene, boundary_points=np.vstack([scene.boundary_points, BOUNDARY[:16]]))

    rig = run(felt_then_separated(edge_in_place))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert end_of(rig)["detail"].startswith("free: nothing pulls back")


def test_separated_does_not_take_a_free_feel_where_attached_boundary_shows() -> None:
    """The load says nothing pulls back; the view shows boundary where it was attached: the
    two disagree and the rounds go on (a slack strand the tug did not take up)."""
    sac = Sac(follows=0.0)

    def attached_in_view(t: float, rig: Rig | None) -> Scene:
        scene = sac(t, rig)  # and the map's uncut stretch shows as boundary, where it was
        return dataclasses.replace(
            scene, boundary_points=np.vstack([scene.boundary_points, BOUNDARY[16:]]))

    rig = felt_then_separated(attached_in_view)
    run(rig)
    assert verdict(rig)["free"] is True
    assert rig.state is RunState.FAILED
    felt_and_seen = Separated(SeparatedParams(  # type: ignore[arg-type]
        min_points=3, frames=1, dissected={}, traction_key=TRACTION_KEY))
    rig.clock.advance(0.1)
    rig.runtime.refresh_scene()
    result = felt_and_seen.check(rig.runtime)
    assert not result.ok
    assert result.reason.startswith("15 boundary points may still be attached")


def test_a_feel_that_is_not_free_leaves_separation_to_sight() -> None:
    """A load that rises with the tug is a hold, or a freed sac stretching before it slides:
    builtin twin seeds 136, 149 and 153 (twelfth session) rose 4-13 mN/mm with every
    attachment cut. So it proves nothing: the view still decides."""
    bare = DissectionMap(BOUNDARY, cut=BOUNDARY)  # every map point cut over: bare by sight
    by_sight_and_feel = Separated(SeparatedParams(  # type: ignore[arg-type]
        min_points=3, frames=1, dissected={}, traction_key=TRACTION_KEY))
    rig = felt_before(feeling(drag, scenes=LiveScenes(Sac(follows=0.0))), HALF_CUT)
    rig.runtime.blackboard.write(TRACTION_KEY, {
        "free": False, "by": "load", "rise_n": 0.05, "tug_mm": 4.0,
        "cut": int(bare.cut.shape[0]), "t": 0.0}, "test")
    with_map(rig, bare)
    rig.runtime.refresh_scene()
    assert by_sight_and_feel.check(rig.runtime).ok


#: As the main tree feels: along the pull, then both ways along the boundary.
THREE_WAYS = one_skill_tree("feel_traction", {**FEEL, "then": ["+y", "-y"]}, timeout="90 s")


def test_a_hold_along_the_boundary_is_felt_though_the_pull_feels_free() -> None:
    """Builtin twin seed 30 at 102 s: the firm neck 41 mm off felt free along the pull alone;
    tugged away from it along the boundary it pulls back."""
    rig = feeling(drag, tree=THREE_WAYS)
    arm = rig.arms["psm2"]
    start = arm.true_cp()
    along_y = start.rotation @ np.array([0.0, 1.0, 0.0])

    def neck(pose: Pose) -> Wrench:
        # a neck toward -y: tugged +y, away from it, it pulls back 5 mN/mm
        away = float((pose.position - start.position) @ along_y)
        return Wrench(-0.005e3 * max(away, 0.0) * along_y, np.zeros(3))

    arm.load = neck
    run(rig)
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("not free along +y: it pulls back more the farther it goes"), detail
    felt = verdict(rig)
    assert felt["free"] is False
    assert felt["along"] == ["-z", "+y"]  # -y was not needed


def test_free_in_every_direction_is_free() -> None:
    rig = feeling(drag, tree=THREE_WAYS)
    start = camera_tip(rig, "psm2")
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    detail = end_of(rig)["detail"]
    for axis in ("-z", "+y", "-y"):
        assert f"free: nothing pulls back along {axis} " in detail
    assert verdict(rig)["along"] == ["-z", "+y", "-y"]
    assert float(np.linalg.norm(camera_tip(rig, "psm2") - start)) < 3e-4  # back at the start


def test_a_free_feel_counts_only_until_energy_goes_somewhere_new() -> None:
    """Builtin twin seed 30 felt free along the pull at 102 s with the firm neck holding; the
    view showed its stretch attached and the rounds cut on. Such a verdict must not stand in
    once nothing attached shows any more: the sac is felt again."""
    felt_and_seen = Separated(SeparatedParams(  # type: ignore[arg-type]
        min_points=3, frames=1, dissected={}, traction_key=TRACTION_KEY))
    rig = felt_before(feeling(drag, scenes=LiveScenes(Sac(follows=0.0))), HALF_CUT, free=True)
    rig.runtime.refresh_scene()
    assert felt_and_seen.check(rig.runtime).ok  # felt on this map: separation
    more_cut = DissectionMap(BOUNDARY, cut=BOUNDARY[:20])
    with_map(rig, more_cut)
    rig.clock.advance(0.1)
    rig.runtime.refresh_scene()
    result = felt_and_seen.check(rig.runtime)
    assert not result.ok
    assert result.reason.endswith("under gallbladder when last seen; separated in 0 of 1 "
                                  "consecutive Scenes")


# ------------------------------------------------------------- came_along: the sac's motion


def soft_hold(d: float) -> float:
    """Held by the slope alone: 2.2 mN/mm past the drag, a 31 mN rise over 16 mm (seed 6's
    firm neck on the twin probe read 2.5 mN/mm; freed builtin 215 read 2.2, 212 4.4)."""
    return drag(d) + 2.2 * max(d - STEP, 0.0)


class SeenSac:
    """Scenes of a sac patch beside the forceps (10 × 6 mm at its tip's depth, 0.25 mm apart),
    each point moved by ``follows(x)`` of the forceps' travel since the first Scene, ``x`` its
    place along the patch from 0 (its far end) to 1 (the jaws): 1 everywhere for a freed sac
    that comes along whole, rising from 0 for one that pivots about a hold at its far end.
    Rendered as a gallbladder mask and an organised cloud (f = 600 px, as the kit's Scenes)."""

    def __init__(self, follows: Callable[[np.ndarray], np.ndarray]) -> None:
        self.follows = follows
        self.start: np.ndarray | None = None
        xs, ys = np.meshgrid(np.arange(0.0, 0.01 + 1e-9, 0.00025),
                             np.arange(-0.003, 0.003 + 1e-9, 0.00025))
        self.along = xs.ravel() / 0.01
        self.patch = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])

    def __call__(self, t: float, rig: Rig | None) -> Scene:
        scene = boundary_here(t, rig)
        if rig is None:
            return scene
        tip = camera_tip(rig, "psm2")
        if self.start is None:
            self.start = tip
        base = self.start + [-0.0105, 0.0, 0.0]  # the patch runs to 0.5 mm short of the jaws
        points = base + self.patch + self.follows(self.along)[:, None] * (tip - self.start)
        uv = np.rint(points[:, :2] / points[:, 2:3] * 600.0 + [320.0, 256.0]).astype(int)
        mask = np.zeros(SHAPE, dtype=bool)
        cloud = np.full((*SHAPE, 3), np.nan)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < SHAPE[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < SHAPE[0])
        mask[uv[inside, 1], uv[inside, 0]] = True
        cloud[uv[inside, 1], uv[inside, 0]] = points[inside]
        return dataclasses.replace(scene, projection=PROJECTION, cloud=cloud,
                                   masks={"gallbladder": mask},
                                   instrument_mask=np.zeros(SHAPE, dtype=bool))


CAME_ALONG = {**FEEL, "came_along": 0.8}  # as the main tree


def whole(x: np.ndarray) -> np.ndarray:
    return np.ones_like(x)


def pivoting(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def test_a_sac_held_by_the_slope_alone_that_comes_along_whole_is_free() -> None:
    """Builtin fossa 212: every attachment cut, 4.4 mN/mm over the last 6 mm and 48 mN of
    rise, its seen edges 0.86 and 0.85 of the tug (docs/skills.md)."""
    rig = run(feeling(soft_hold, CAME_ALONG, scenes=LiveScenes(SeenSac(whole))))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    detail = end_of(rig)["detail"]
    assert detail.startswith("free: it came along, though it pulled back more the farther it "
                             "went (the load rose 0.031 N over a 16 mm tug, 2.2 mN/mm")
    assert "trailing and leading edges moved 1.00 and 1.00 of the tug" in detail
    felt = verdict(rig)
    assert felt["free"] is True
    assert felt["came_along"] == {"-z": [pytest.approx(1.0, abs=0.02)] * 2}


def test_without_came_along_the_same_sac_is_not_free() -> None:
    rig = run(feeling(soft_hold, FEEL, scenes=LiveScenes(SeenSac(whole))))
    assert rig.state is RunState.FAILED
    assert verdict(rig)["came_along"] == {}


def test_a_sac_that_pivots_about_a_hold_stays_held() -> None:
    """The firm neck tugged toward it on the twin probe (seed 6, +y): the seen sac's leading
    edge moved 0.08 of the tug, its trailing 0.72."""
    rig = run(feeling(soft_hold, CAME_ALONG, scenes=LiveScenes(SeenSac(pivoting))))
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("not free: it pulls back more the farther it goes")
    assert "not both 0.80: it did not come along" in detail
    trailing, leading = verdict(rig)["came_along"]["-z"]  # type: ignore[index]
    assert trailing < 0.1 < 0.9 < leading


def test_came_along_never_overrules_a_rise() -> None:
    """A taut link stops the tug at 0.1 N of rise whatever the view shows."""
    rig = run(feeling(lambda d: drag(d) + 20.0 * max(d - STEP, 0.0), CAME_ALONG,
                      scenes=LiveScenes(SeenSac(whole))))
    assert rig.state is RunState.FAILED
    assert "the load rose 0.120 N over a 8 mm tug" in end_of(rig)["detail"]
    assert verdict(rig)["came_along"] == {}


def test_without_a_seen_sac_the_load_decides() -> None:
    rig = run(feeling(soft_hold, CAME_ALONG))  # the kit's Scenes have no cloud
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].endswith("the sac's motion not seen")


@pytest.mark.parametrize("fraction", [0.0, 1.5])
def test_came_along_is_a_fraction_of_the_tug(fraction: float) -> None:
    with pytest.raises(ValidationError):
        FeelTractionParams(arm="psm2", came_along=fraction)
