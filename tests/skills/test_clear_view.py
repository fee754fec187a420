"""``clear_view``: the hook's shaft moved off the stretch of the map still to cut.

On the rig the hook's remote centre of motion is 50 mm to the camera's right at the camera's
own depth, so the shaft runs from the tip (10, 0, 95) mm up and to the right, over the
boundary (x 10-40 mm at y = 0): the geometry of twin oracle seed 90, where the shaft lay along
the five attachments left and the Scene showed no boundary at all.
"""

from __future__ import annotations

import numpy as np

from executive.geometry import Pose
from executive.motion import MotionLimits, WorkspaceEnvelope
from executive.supervisor import RunState
from executive.testing import Rig
from skills.clear_view import hidden_by_shaft, shaft_samples
from skills.dissection_map import DissectionMap
from tests.skills.kit import (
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
from tests.skills.test_dissection_skills import BOUNDARY, Tissue, with_map

CLEAR = {"arm": "psm1", "speed": "10 mm/s"}
#: Cut over from x = 10 to 25 mm; the rest, under the shaft, is still to cut.
HALF_CUT = DissectionMap(BOUNDARY, cut=BOUNDARY[:16])
RCM = np.array([0.05, 0.0, 0.0])  # psm1's base origin in the camera frame (RIG_REGISTRATIONS)


def clearing(dissection: DissectionMap, tree: str | None = None, **options: object) -> Rig:
    tissue = Tissue()
    return with_map(rig_with(tree or one_skill_tree("clear_view", CLEAR), LiveScenes(tissue),
                             **options), dissection)


def hidden_from(rig: Rig, points: np.ndarray) -> int:
    """How many of ``points`` the hook's shaft hides where the hook truly is now."""
    rig.runtime.refresh_scene()
    scene = rig.runtime.scene
    assert scene is not None
    shaft = shaft_samples(camera_tip(rig, "psm1"), RCM, 0.002)
    return int(hidden_by_shaft(scene, points, shaft, 0.0042, 0.003).sum())


def test_the_rig_hook_hides_the_uncut_half_of_the_map() -> None:
    rig = clearing(HALF_CUT)
    assert hidden_from(rig, BOUNDARY[16:]) >= 10


def test_clear_view_moves_the_shaft_off_what_is_left_to_cut() -> None:
    rig = run(clearing(HALF_CUT))
    assert rig.state is RunState.SUCCEEDED
    assert hidden_from(rig, BOUNDARY[16:]) == 0
    moved = camera_tip(rig, "psm1") - [0.01, 0.0, 0.095]
    assert 0.005 < float(np.linalg.norm(moved)) <= np.hypot(0.03, 0.005) + 1e-3
    assert "hides 0" in end_of(rig)["detail"]
    assert last_command_is_hold(rig, "psm1")


def test_clear_view_moves_nothing_when_the_hook_hides_nothing() -> None:
    beside = DissectionMap(BOUNDARY + [0.0, 0.02, 0.0])  # 20 mm below the shaft's line
    rig = run(clearing(beside))
    assert rig.state is RunState.SUCCEEDED
    assert "hides none of the 31 uncut map points" in end_of(rig)["detail"]
    assert not rig.arms["psm1"].servo_goals


def test_what_was_cut_over_does_not_need_to_be_seen() -> None:
    rig = run(clearing(DissectionMap(BOUNDARY, cut=BOUNDARY)))
    assert rig.state is RunState.SUCCEEDED
    assert "none of the 0 uncut" in end_of(rig)["detail"]
    assert not rig.arms["psm1"].servo_goals


def test_without_a_map_there_is_nothing_to_keep_in_view() -> None:
    tissue = Tissue()
    rig = run(rig_with(one_skill_tree("clear_view", CLEAR), LiveScenes(tissue)))
    assert rig.state is RunState.SUCCEEDED
    assert end_of(rig)["detail"] == "no attached map: nothing to keep in view"


def test_clear_view_fails_with_nothing_moved_when_every_pose_is_refused() -> None:
    # The envelope stops 1 mm around the tip: every candidate lies outside it.
    tight = MotionLimits(workspace=WorkspaceEnvelope(min_xyz=(0.009, -0.001, 0.09),
                                                     max_xyz=(0.011, 0.001, 0.1)))
    rig = run(clearing(HALF_CUT, motion_limits=tight))
    assert rig.state is RunState.FAILED
    assert "no pose within 30 mm hides fewer" in end_of(rig)["detail"]
    assert not rig.arms["psm1"].servo_goals


def test_clear_view_keeps_the_hook_off_the_forceps() -> None:
    # With 10 cm of clearance asked, no pose is far enough from the forceps' shaft.
    tree = one_skill_tree("clear_view", {**CLEAR, "forceps_clearance": "100 mm"})
    rig = run(clearing(HALF_CUT, tree))
    assert rig.state is RunState.FAILED
    assert "refused" in end_of(rig)["detail"]
    assert not rig.arms["psm1"].servo_goals
    # Without a forceps arm to keep clear of, the same request moves.
    tree = one_skill_tree("clear_view", {**CLEAR, "forceps_clearance": "100 mm",
                                         "forceps_arm": None})
    assert run(clearing(HALF_CUT, tree)).state is RunState.SUCCEEDED


def test_clear_view_needs_a_fresh_scene() -> None:
    rig = with_map(rig_with(one_skill_tree("clear_view", CLEAR), LiveScenes(stale(5.0))),
                   HALF_CUT)
    run(rig)
    assert rig.state is RunState.FAILED
    assert "no fresh Scene" in end_of(rig)["detail"]
    assert not rig.arms["psm1"].servo_goals


def test_clear_view_preempted_mid_move_holds_the_arm() -> None:
    slow = preempted_tree("clear_view", {**CLEAR, "speed": "2 mm/s"}, after="0.5 s")
    rig = run(clearing(HALF_CUT, slow))
    assert rig.arms["psm1"].servo_goals  # it was moving
    assert len(safe_stops(rig)) == 1
    assert last_command_is_hold(rig, "psm1")


def test_a_bias_does_not_move_the_goal() -> None:
    """A relative move in kinematics: the same displacement with 3 mm of bias."""
    moved = []
    for bias in (None, {"psm1": Pose.from_translation([0.003, 0.0, 0.0])}):
        rig = clearing(HALF_CUT, bias=bias)
        start = camera_tip(rig, "psm1")
        moved.append(camera_tip(run(rig), "psm1") - start)
    assert np.linalg.norm(moved[0]) > 0.005
    assert np.allclose(moved[0], moved[1], atol=1e-3)


def test_the_lift_is_taken_only_where_it_shows_more() -> None:
    """Oracle seed 90: four moves each lifted the hook 5 mm, and with the recovery back-offs it
    reached the envelope 39 mm from the camera, where its keypoints were lost. Beside the
    shaft's line, a move across the image clears the stretch without the lift."""
    beside = BOUNDARY[16:] + [0.0, 0.006, 0.0]
    rig = clearing(DissectionMap(beside))
    assert hidden_from(rig, beside) > 0
    run(rig)
    assert rig.state is RunState.SUCCEEDED
    assert hidden_from(rig, beside) == 0
    moved = camera_tip(rig, "psm1") - [0.01, 0.0, 0.095]
    assert abs(moved[2]) < 1e-3, moved
