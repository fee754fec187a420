"""``approach``: along the tool axis onto the Scene's target, with visual correction."""

from __future__ import annotations

import dataclasses

import numpy as np

from executive.geometry import Pose
from executive.supervisor import RunState
from executive.testing import make_scene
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
    assert not rig.arms["psm2"].servo_goals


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
