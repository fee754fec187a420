"""``follow_boundary``: online targets along the boundary, with the DESIGN §8.5 checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from executive.geometry import Pose
from executive.supervisor import RunState
from executive.testing import Rig, make_scene
from executive.tree.diagnostics import TreeLoadError
from perception.scene import Scene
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

FOLLOW = {"arm": "psm1", "lookahead": "1 cm", "min_distance": "1 mm", "cone": "60 deg",
          "speed": "3 mm/s"}
#: The boundary starts where the hook starts (10, 0, 95) mm and runs 30 mm along +x.
CENTRE = (0.025, 0.0, 0.095)


def boundary_here(t: float, rig: Rig | None) -> Scene:
    return make_scene(t, shape="curved", centre=CENTRE, n_points=31, latency=LATENCY)


def test_follows_the_boundary_to_its_end() -> None:
    rig = run(rig_with(one_skill_tree("follow_boundary", FOLLOW, timeout="30 s"),
                       LiveScenes(boundary_here)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    end = make_scene(0.0, shape="curved", centre=CENTRE, n_points=31).boundary_points[-1]
    assert np.linalg.norm(camera_tip(rig, "psm1") - end) < 0.0015
    detail = end_of(rig)["detail"]
    assert detail.startswith("round complete after")
    assert "no boundary point more than 1.0 mm" in detail
    commands = [e for e in rig.named("motion.command") if e.get("kind") == "servo_cp"]
    assert all(e["speed"] <= 0.003 + 1e-12 for e in commands)  # the cut speed cap, as sent
    assert max(e["step"] for e in commands) <= 0.003 * 0.1 + 1e-9
    assert rig.arms["psm1"].commands[-1].kind == "hold"


def test_with_end_dwell_the_hook_stays_at_the_end_before_the_round_ends() -> None:
    def finish(params: dict[str, object]) -> tuple[float, str]:
        rig = run(rig_with(one_skill_tree("follow_boundary", params, timeout="30 s"),
                           LiveScenes(boundary_here)))
        assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
        end = end_of(rig)
        return float(end["t"]), str(end["detail"])

    plain_t, plain = finish(FOLLOW)
    dwell_t, dwelt = finish({**FOLLOW, "end_dwell": "0.5 s"})
    assert 0.5 - 1e-6 <= dwell_t - plain_t <= 0.6 + 1e-6  # one tick of slack
    # the same targets: the end is counted once, not on every tick of the dwell
    assert dwelt.split(":")[0] == plain.split(":")[0]


def test_with_clear_of_the_round_starts_clear_of_the_forceps() -> None:
    """Twin seed 12: the boundary's first point lay 3.5 mm from the forceps, the interlock
    tripped at every start, and no round got going."""
    from skills.boundary_targets import first_target

    points = make_scene(0.0, shape="curved", centre=CENTRE, n_points=31).boundary_points
    forceps = points[:3].mean(axis=0)[None, :]
    start = first_target(points, avoid=forceps, clearance=0.008)
    assert start is not None
    assert float(np.linalg.norm(start - forceps[0])) >= 0.008
    assert np.linalg.norm(points - forceps[0], axis=1)[0] < 0.008  # the plain start is not
    assert first_target(points, avoid=points, clearance=0.008) is None


def test_rereads_the_boundary_from_every_new_scene() -> None:
    def drifting(t: float, rig: Rig | None) -> Scene:
        shift = 0.0015 if t > 3.0 else 0.0  # the tissue moves 1.5 mm toward +y mid-round
        centre = (CENTRE[0], CENTRE[1] + shift, CENTRE[2])
        return make_scene(t, shape="curved", centre=centre, n_points=31, latency=LATENCY)

    rig = run(rig_with(one_skill_tree("follow_boundary", FOLLOW, timeout="30 s"),
                       LiveScenes(drifting)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert camera_tip(rig, "psm1")[1] == pytest.approx(0.0015, abs=5e-4)


def test_refuses_a_first_target_more_than_10_mm_away() -> None:
    rig = run(rig_with(one_skill_tree("follow_boundary", FOLLOW)))  # boundary starts 25 mm off
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("unsafe target: next target 25.")
    assert "> 10.0 mm" in detail
    assert not rig.arms["psm1"].servo_goals


def test_refuses_a_target_off_the_boundary_direction() -> None:
    def turning(t: float, rig: Rig | None) -> Scene:
        scene = boundary_here(t, rig)
        if t < 2.0 or rig is None:
            return scene
        # the boundary suddenly runs along y through the hook: the old target is sideways
        tip = camera_tip(rig, "psm1")
        ys = np.linspace(-0.015, 0.015, 31)
        points = np.column_stack([np.full(31, tip[0]), tip[1] + ys, np.full(31, tip[2])])
        return dataclasses.replace(scene, boundary_points=points)

    rig = run(rig_with(one_skill_tree("follow_boundary", FOLLOW, timeout="30 s"),
                       LiveScenes(turning)))
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert "off the boundary direction > ±60°" in detail
    assert "tip (" in detail


def test_fails_when_the_boundary_is_lost() -> None:
    scenes = LiveScenes(lambda t, rig: dataclasses.replace(
        boundary_here(t, rig), boundary_points=np.zeros((0, 3))))
    rig = run(rig_with(one_skill_tree("follow_boundary", FOLLOW), scenes))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"] == "boundary lost (0 points) after 0 targets"


def test_fails_when_the_hook_track_is_lost() -> None:
    rig = run(rig_with(one_skill_tree("follow_boundary", FOLLOW),
                       LiveScenes(boundary_here, tips=False)))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("lost track: pch")


def test_fails_on_a_stale_scene() -> None:
    rig = run(rig_with(one_skill_tree("follow_boundary", FOLLOW), LiveScenes(stale(1.0))))
    assert rig.state is RunState.FAILED
    assert "stale" in end_of(rig)["detail"]


def test_speed_above_the_cut_cap_is_a_load_error() -> None:
    with pytest.raises(TreeLoadError, match="speed"):
        rig_with(one_skill_tree("follow_boundary", {**FOLLOW, "speed": "6 mm/s"}))


def test_the_direction_test_cannot_start_beyond_the_tip_interlock() -> None:
    # Skipping it for targets up to 2 mm away is safe only because the energy interlock holds
    # the tip within 2 mm of the boundary; beyond that a sideways target would go unchecked.
    with pytest.raises(TreeLoadError, match="direction_check_from"):
        rig_with(one_skill_tree("follow_boundary", {**FOLLOW, "direction_check_from": "3 mm"}))


def test_times_out_safely() -> None:
    rig = run(rig_with(one_skill_tree("follow_boundary", FOLLOW, timeout="2 s"),
                       LiveScenes(boundary_here)))
    assert rig.state is RunState.FAILED
    assert rig.named("timeout.expired")
    assert len(safe_stops(rig)) == 1
    assert rig.arms["psm1"].commands[-1].kind == "hold"


def test_preempted_runs_its_safe_stop() -> None:
    rig = run(rig_with(preempted_tree("follow_boundary", FOLLOW, after="1 s"),
                       LiveScenes(boundary_here)))
    assert end_of(rig)["reason"] == "preempted"
    assert safe_stops(rig)[0]["arms"] == ["psm1"]
    assert rig.arms["psm1"].commands[-1].kind == "hold"


def two_pieces(t: float, rig: Rig | None) -> Scene:
    """The boundary under the hook, and a second piece 30 mm away that the order puts first
    (twin seed 24: with the hook standing on the start it reached, the first point jumped)."""
    scene = boundary_here(t, rig)
    far = np.column_stack([np.linspace(-0.03, -0.02, 11), np.full(11, 0.02), np.full(11, 0.11)])
    return dataclasses.replace(scene, boundary_points=np.vstack([far, scene.boundary_points]))


def test_with_start_at_tip_the_round_starts_where_the_hook_stands() -> None:
    plain = run(rig_with(one_skill_tree("follow_boundary", FOLLOW), LiveScenes(two_pieces)))
    assert plain.state is RunState.FAILED
    assert end_of(plain)["detail"].startswith("unsafe target: next target 4")  # the far piece
    here = run(rig_with(one_skill_tree("follow_boundary", {**FOLLOW, "start_at_tip": "2 mm"},
                                       timeout="30 s"), LiveScenes(two_pieces)))
    assert here.state is RunState.SUCCEEDED, here.supervisor.reason
    end = boundary_here(0.0, None).boundary_points[-1]
    assert np.linalg.norm(camera_tip(here, "psm1") - end) < 0.0015  # along the near piece


def test_start_at_tip_does_not_start_a_round_beside_the_forceps() -> None:
    from skills.boundary_targets import nearest_point

    points = boundary_here(0.0, None).boundary_points
    tip = points[0] + np.array([0.0, 0.0005, 0.0])
    assert nearest_point(points, tip, within=0.002, clearance=0.008) is not None
    forceps = points[:1]
    assert nearest_point(points, tip, within=0.002, avoid=forceps,
                         clearance=0.008) is None  # all near ones too close


class HookHiddenPast(LiveScenes):
    """The rig's Scenes, without the hook once it is past ``x`` (its tip under the edge it
    cuts and the rest of it behind the sac, as on twin seed 40)."""

    def __init__(self, x: float) -> None:
        super().__init__(boundary_here)
        self.x = x

    def __call__(self, now: float) -> Scene:
        scene = super().__call__(now)
        if self.rig is None or camera_tip(self.rig, "psm1")[0] < self.x:
            return scene
        hidden = {k: v for k, v in scene.instruments.items() if k != "pch"}
        return dataclasses.replace(scene, instruments=hidden)


HOOK_BIAS = {"psm1": Pose.from_translation([0.003, 0.0, 0.0])}  # 3 mm kinematic error


@pytest.mark.parametrize(("blind", "fails_beyond"), [("0 mm", 0.015), ("3 mm", 0.018)])
def test_a_lost_hook_track_is_followed_blind_only_within_blind_travel(
        blind: str, fails_beyond: float) -> None:
    params = {**FOLLOW, "blind_travel": blind}
    rig = run(rig_with(one_skill_tree("follow_boundary", params), HookHiddenPast(0.015),
                       bias=HOOK_BIAS))
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("lost track: pch")
    tip_x = camera_tip(rig, "psm1")[0]
    assert fails_beyond - 0.0005 <= tip_x <= fails_beyond + 0.001
    if blind != "0 mm":
        assert "blind_travel 3.0 mm" in detail
