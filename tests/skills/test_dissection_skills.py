"""The dissection map in the skills: map_boundary writes it, energize traces into it, and
approach, follow_boundary, separated and attached_boundary read what is left to cut."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from pydantic import ValidationError

from executive.metrics import MetricsCollector
from executive.supervisor import RunState
from executive.testing import Rig, make_scene
from perception.scene import Scene
from skills.conditions import (
    AttachedBoundary,
    AttachedBoundaryParams,
    GraspAwayClear,
    GraspAwayClearParams,
    Separated,
    SeparatedParams,
)
from skills.dissection_map import DISSECTION_KEY, DissectionMap
from skills.traction_check import TRACTION_KEY
from tests.skills.kit import (
    LATENCY,
    LiveScenes,
    camera_tip,
    end_of,
    one_skill_tree,
    rig_with,
    run,
    stale,
)

FOLLOW = {"arm": "psm1", "lookahead": "1 cm", "min_distance": "1 mm", "cone": "60 deg",
          "speed": "3 mm/s", "dissected": {}}
#: The boundary starts where the hook starts (10, 0, 95) mm and runs 30 mm along +x.
CENTRE = (0.025, 0.0, 0.095)


def boundary_here(t: float, rig: Rig | None) -> Scene:
    return make_scene(t, shape="curved", centre=CENTRE, n_points=31, latency=LATENCY)


BOUNDARY = boundary_here(0.0, None).boundary_points  # x from 10 to 40 mm


def with_map(rig: Rig, dissection: DissectionMap) -> Rig:
    """The rig with a dissection map already on its blackboard (as map_boundary and energize
    leave it in a task tree)."""
    rig.runtime.blackboard.declare(DISSECTION_KEY)
    rig.runtime.blackboard.write(DISSECTION_KEY, dissection, "test")
    return rig


def on_board(rig: Rig) -> DissectionMap:
    value = rig.runtime.blackboard.read(DISSECTION_KEY)
    assert isinstance(value, DissectionMap)
    return value


# ----------------------------------------------------------------------------- map_boundary


def test_map_boundary_pools_new_scenes_into_the_attached_map() -> None:
    rig = run(rig_with(one_skill_tree("map_boundary", {"frames": 3}), LiveScenes(boundary_here)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    dissection = on_board(rig)
    assert dissection.mapped
    assert dissection.cut.shape[0] == 0
    # the rig's Scene is the same boundary each frame: pooling thins, it does not pile up
    assert dissection.attached.shape[0] == BOUNDARY.shape[0]
    assert "from 3 Scenes" in end_of(rig)["detail"]


def test_map_boundary_tells_perception_where_the_boundary_is_attached() -> None:
    rig = run(rig_with(one_skill_tree("map_boundary", {"frames": 3}), LiveScenes(boundary_here)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert len(rig.perception.boundary_priors) == 1  # once, with the map it wrote
    _, prior = rig.perception.boundary_priors[0]
    assert np.array_equal(prior, on_board(rig).attached)


def test_map_boundary_extends_a_map_and_keeps_its_trace() -> None:
    elsewhere = BOUNDARY + [0.0, 0.02, 0.0]
    rig = with_map(rig_with(one_skill_tree("map_boundary", {"frames": 2}),
                            LiveScenes(boundary_here)),
                   DissectionMap(elsewhere, cut=elsewhere[:3]))
    run(rig)
    dissection = on_board(rig)
    assert dissection.attached.shape[0] == 2 * BOUNDARY.shape[0]
    assert dissection.cut.shape[0] == 3


def test_map_boundary_records_whether_the_interface_was_in_view() -> None:
    def running_off(t: float, rig: Rig | None) -> Scene:
        """The boundary runs on to the image's bottom edge (twin seed 65's neck)."""
        scene = Tissue()(t, rig)
        edge = np.vstack([scene.boundary_points, [[0.04, 0.0425, 0.1]]])  # v = 511 px
        return dataclasses.replace(scene, boundary_points=edge)

    def organ_at_the_edge(t: float, rig: Rig | None) -> Scene:
        """The sac reaches the image's edge away from the interface (the fundus)."""
        scene = Tissue()(t, rig)
        mask = np.array(scene.masks["gallbladder"])
        mask[-1, 300:340] = True
        return dataclasses.replace(scene, masks={"gallbladder": mask})

    in_view = run(rig_with(one_skill_tree("map_boundary", {"frames": 2}), LiveScenes(Tissue())))
    assert on_board(in_view).interface_in_view
    assert "px inside the image" in end_of(in_view)["detail"]
    assert on_board(run(rig_with(one_skill_tree("map_boundary", {"frames": 2}),
                                 LiveScenes(organ_at_the_edge)))).interface_in_view
    off = run(rig_with(one_skill_tree("map_boundary", {"frames": 2}), LiveScenes(running_off)))
    assert not on_board(off).interface_in_view
    assert "the interface's ends 0 px inside the image" in end_of(off)["detail"]
    unknown = run(rig_with(one_skill_tree("map_boundary", {"frames": 2}),
                           LiveScenes(boundary_here)))  # no mask, no projection: cannot tell
    assert not on_board(unknown).interface_in_view
    assert "ends unknown" in end_of(unknown)["detail"]
    # once one mapping saw it whole, the map keeps it (the attachments were all in view)
    extended = with_map(rig_with(one_skill_tree("map_boundary", {"frames": 2}),
                                 LiveScenes(running_off)),
                        DissectionMap(BOUNDARY, interface_in_view=True))
    assert on_board(run(extended)).interface_in_view


def test_map_boundary_waits_for_fresh_scenes_with_a_boundary() -> None:
    rig = run(rig_with(one_skill_tree("map_boundary", {"frames": 2}, timeout="1 s"),
                       LiveScenes(stale(1.0))))
    assert rig.state is RunState.FAILED
    assert rig.runtime.blackboard.read(DISSECTION_KEY) is None  # nothing written
    assert "stale" in end_of(rig)["detail"]


# --------------------------------------------------------------------------- energize trace


def traced_energy(duration: str) -> str:
    child = {"parallel": {"policy": "one", "children": [
        {"skill": "wait", "params": {"duration": duration}},
        {"skill": "energize", "name": "under_test",
         "params": {"mode": "cut", "max_on": "0.5 s", "trace": "psm1"}},
    ]}}
    guard = {"guard": {"energy": True, "conditions": [
        {"condition": "arm_ready", "params": {"arm": "psm1"}}], "child": child}}
    return json.dumps({"name": "t", "version": 1, "root": guard})


def test_energize_traces_the_hook_where_energy_was_granted() -> None:
    rig = with_map(rig_with(traced_energy("1.5 s")), DissectionMap(BOUNDARY))
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    dissection = on_board(rig)
    assert dissection.attached.shape[0] == BOUNDARY.shape[0]  # the attached map is kept
    assert dissection.cut.shape[0] >= 1
    hook = camera_tip(rig, "psm1")  # the hook held still: every traced point is where it is
    assert np.allclose(dissection.cut, hook, atol=1e-3)
    writes = [a for a in rig.runtime.blackboard.activity if a.key == DISSECTION_KEY]
    pulses = len(rig.energy_unit.on_intervals())
    assert pulses >= 2
    assert 2 <= len(writes) <= pulses + 2  # per pulse and at the end, not per tick
    assert all(len(repr(a.value)) < 80 for a in writes)  # the audit log shows sizes, no arrays


def test_energize_tells_perception_what_is_left_uncut() -> None:
    rig = with_map(rig_with(traced_energy("1.5 s")), DissectionMap(BOUNDARY))
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    priors = rig.perception.boundary_priors
    assert priors, "the traced energy advised perception"
    _, last = priors[-1]
    hook = camera_tip(rig, "psm1")
    # The map's points the energised hook passed within the cut radius (1 mm) are cut over:
    # no longer where the boundary may be attached.
    near_hook = np.linalg.norm(BOUNDARY - hook, axis=1) <= 0.001
    assert near_hook.any(), "the hook stood on the mapped boundary"
    assert last.shape[0] == BOUNDARY.shape[0] - int(near_hook.sum())
    assert np.all(np.linalg.norm(last - hook, axis=1) > 0.001)


def test_energize_without_a_map_gives_no_advice() -> None:
    rig = run(rig_with(traced_energy("1 s")))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert on_board(rig).cut.shape[0] >= 1
    assert rig.perception.boundary_priors == []


def test_energize_traces_nothing_when_energy_is_refused() -> None:
    rig = with_map(rig_with(traced_energy("1 s")), DissectionMap(BOUNDARY))
    rig.energy_unit.pedal_pressed = True
    run(rig)
    assert rig.state is RunState.FAILED
    assert on_board(rig).cut.shape[0] == 0


# ------------------------------------------------------------------ follow_boundary, approach


def test_follow_boundary_skips_what_was_cut_over() -> None:
    far_half = BOUNDARY[BOUNDARY[:, 0] > 0.025]
    rig = with_map(rig_with(one_skill_tree("follow_boundary", FOLLOW, timeout="30 s"),
                            LiveScenes(boundary_here)),
                   DissectionMap(BOUNDARY, cut=far_half))
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    # the round ends before the stretch already cut (its 1 mm radius) instead of at x = 40 mm
    assert 0.0235 < camera_tip(rig, "psm1")[0] < 0.0255


def test_the_metrics_pool_only_the_boundary_the_hook_followed() -> None:
    # The Scene's far half is freed edge lying 4 mm across from where the boundary was mapped
    # attached (the twin's freed edge springs back toward the forceps as it is cut): the
    # Scene's boundary pools that move, the followed boundary (the map's near half) does not.
    freed = BOUNDARY[:, 0] > 0.025
    moved = BOUNDARY + np.where(freed[:, None], [0.0, 0.004, 0.0], 0.0)

    def freed_far_half(t: float, rig: Rig | None) -> Scene:
        scene = boundary_here(t, rig)
        points = moved if t > 0.5 else BOUNDARY  # the far half moves off once the round runs
        return dataclasses.replace(scene, boundary_points=points)

    tree = json.dumps({"name": "t", "version": 1, "root": {"repeat": {"count": 1, "child": {
        "timeout": {"duration": "30 s", "child": {"skill": "follow_boundary",
                                                  "params": FOLLOW}}}}}})
    rig = with_map(rig_with(tree, LiveScenes(freed_far_half)), DissectionMap(BOUNDARY))
    metrics = MetricsCollector(rig.runtime)
    rig.runner.on_tick = lambda _runner: metrics.on_tick()
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    (round_,) = metrics.summary(rig.state.value, 0)["per_round"]
    assert round_["rmse_mm"] > 1.0  # the Scene's boundary holds the freed half's move
    assert round_["followed_rmse_mm"] < 0.05  # the hook followed only the mapped near half
    assert metrics.summary(rig.state.value, 0)["mean_followed_rmse_mm"] == round_[
        "followed_rmse_mm"]


def test_follow_boundary_fails_when_nothing_is_left_to_cut() -> None:
    rig = with_map(rig_with(one_skill_tree("follow_boundary", FOLLOW), LiveScenes(boundary_here)),
                   DissectionMap(BOUNDARY, cut=BOUNDARY))
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("nothing left to cut: of 31 boundary points 0 may")


def test_approach_boundary_start_goes_to_the_first_point_left() -> None:
    params = {"arm": "psm1", "target": "boundary_start", "along": "+z", "dissected": {}}
    points = make_scene(0.0, shape="curved").boundary_points
    rig = with_map(rig_with(one_skill_tree("approach", params)),
                   DissectionMap(points, cut=points[:5]))
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    cut_over = np.linalg.norm(points[:, None] - points[None, :5], axis=2).min(axis=1) <= 0.001
    first_left = points[~cut_over][0]
    assert np.linalg.norm(camera_tip(rig, "psm1") - first_left) < 6e-4


# ------------------------------------------------------------- separated, attached_boundary

#: The rig's camera, made up for these Scenes: 600 px focal length, 640×512.
PROJECTION = np.array([[600.0, 0.0, 320.0, 0.0], [0.0, 600.0, 256.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
SHAPE = (512, 640)


def gallbladder_along(points: np.ndarray) -> np.ndarray:
    mask = np.zeros(SHAPE, dtype=bool)
    uv = points[:, :2] / points[:, 2:3] * 600.0 + [320.0, 256.0]
    for u, v in uv.astype(int):
        mask[max(0, v - 30):v + 1, u] = True
    return mask


class Tissue:
    """Scenes of a gallbladder whose boundary is attached, then freed (its edge moves 6 mm)."""

    def __init__(self) -> None:
        self.freed = False
        self.tool_over: np.ndarray | None = None  # an instrument's pixels, if any

    def __call__(self, t: float, rig: Rig | None) -> Scene:
        scene = boundary_here(t, rig)
        edge = scene.boundary_points + ([0.0, -0.006, 0.0] if self.freed else 0.0)
        tool = np.zeros(SHAPE, dtype=bool) if self.tool_over is None else self.tool_over
        return dataclasses.replace(scene, boundary_points=edge,
                                   masks={"gallbladder": gallbladder_along(edge)},
                                   projection=PROJECTION, instrument_mask=tool)


def serving(tissue: Tissue, dissection: DissectionMap) -> Rig:
    rig = with_map(rig_with(one_skill_tree("wait_for_scene", {"min_points": 0}),
                            LiveScenes(tissue)), dissection)
    rig.runtime.refresh_scene()
    return rig


def next_scene(rig: Rig) -> None:
    rig.clock.advance(0.1)
    rig.runtime.refresh_scene()


def test_separated_by_the_map_while_the_free_edge_still_lies_beside_the_liver() -> None:
    """Twin seed 28: every attachment cut, 120-270 boundary points for 100 s after."""
    tissue = Tissue()
    rig = serving(tissue, DissectionMap(BOUNDARY, cut=BOUNDARY[:16]))
    by_map = Separated(SeparatedParams(min_points=5, frames=2, dissected={}))  # type: ignore[arg-type]
    by_scene = Separated(SeparatedParams(min_points=5, frames=2))
    result = by_map.check(rig.runtime)
    assert not result.ok
    assert result.values["attached_points"] >= 10
    tissue.freed = True
    results = []
    for _ in range(2):
        next_scene(rig)
        results.append(by_map.check(rig.runtime).ok)
        assert not by_scene.check(rig.runtime).ok  # 31 boundary points: the Scene rule waits
    assert results == [False, True]
    assert by_map.check(rig.runtime).values["uncut_covered"] == 0


def test_confirmed_by_feel_what_the_map_shows_separated_waits_for_a_free_feel() -> None:
    """Builtin strand 189 and 190 (seventeenth session): every map point seen bare, nothing
    attached showing, and the firm neck holding 50 mm from the jaws, out of sight; 189's feel
    had just read it held (0.41 N). Seen is not enough: felt free since the last cut is."""
    tissue = Tissue()
    tissue.freed = True
    dissection = DissectionMap(BOUNDARY, cut=BOUNDARY[:16])
    rig = serving(tissue, dissection)
    confirmed = Separated(SeparatedParams(  # type: ignore[arg-type]
        min_points=5, frames=1, dissected={}, traction_key=TRACTION_KEY, confirm_by_feel=True))
    by_sight = Separated(SeparatedParams(min_points=5, frames=1, dissected={}))  # type: ignore[arg-type]
    assert by_sight.check(rig.runtime).ok

    def felt(free: bool, cut: int) -> None:
        rig.runtime.blackboard.write(TRACTION_KEY, {"free": free, "by": "load", "cut": cut},
                                     client="test")

    rig.runtime.blackboard.declare(TRACTION_KEY)
    unfelt = confirmed.check(rig.runtime)
    assert not unfelt.ok
    assert unfelt.reason == "seen separated, not felt free since the last cut"
    felt(False, cut=16)
    held = confirmed.check(rig.runtime)
    assert not held.ok
    assert held.reason.endswith("(felt not free)")
    felt(True, cut=15)  # felt free, but energy has gone somewhere new since
    next_scene(rig)
    assert not confirmed.check(rig.runtime).ok
    felt(True, cut=16)
    next_scene(rig)
    assert confirmed.check(rig.runtime).ok


def test_confirm_by_feel_needs_the_key_of_the_feel() -> None:
    with pytest.raises(ValidationError, match="confirm_by_feel needs traction_key"):
        SeparatedParams(confirm_by_feel=True)


def test_the_map_does_not_separate_while_an_instrument_hides_an_uncut_stretch() -> None:
    tissue = Tissue()
    tissue.freed = True
    tool = np.zeros(SHAPE, dtype=bool)
    end = BOUNDARY[-1]
    u, v = (end[:2] / end[2] * 600.0 + [320.0, 256.0]).astype(int)
    tool[v - 8:v + 8, u - 8:u + 8] = True  # over the uncut end of where it was attached
    tissue.tool_over = tool
    rig = serving(tissue, DissectionMap(BOUNDARY, cut=BOUNDARY[:16]))
    separated = Separated(SeparatedParams(min_points=5, frames=1, dissected={}))  # type: ignore[arg-type]
    for _ in range(3):
        next_scene(rig)
        result = separated.check(rig.runtime)
        assert not result.ok
    assert "not seen clear of instruments since the last energy" in result.reason
    tissue.tool_over = None  # the hook moved off: bare liver where it was attached
    next_scene(rig)
    assert separated.check(rig.runtime).ok


def test_attached_boundary_counts_only_what_may_still_be_attached() -> None:
    tissue = Tissue()
    beside = [0.0, 0.0004, 0.0]  # the hook's path, 0.4 mm beside the boundary
    rig = serving(tissue, DissectionMap(BOUNDARY, cut=BOUNDARY[:28] + beside))
    left = AttachedBoundary(AttachedBoundaryParams(min_points=5))
    result = left.check(rig.runtime)
    assert not result.ok  # the 3 points past the cut, 1.1 mm and more from it
    assert result.values == {"boundary_points": 31, "attached_points": 3}
    rig = serving(tissue, DissectionMap(BOUNDARY, cut=BOUNDARY[:10]))
    assert left.check(rig.runtime).ok
    assert AttachedBoundary(AttachedBoundaryParams(min_points=5)).check(
        rig_with(one_skill_tree("wait_for_scene", {"min_points": 0})).runtime).ok is False


@pytest.mark.parametrize("dissected", [None, {}])
def test_without_a_map_the_conditions_fall_back_to_the_scene(dissected: object) -> None:
    rig = rig_with(one_skill_tree("wait_for_scene", {"min_points": 0}), LiveScenes(Tissue()))
    rig.runtime.refresh_scene()
    assert AttachedBoundary(AttachedBoundaryParams()).check(rig.runtime).ok
    params = SeparatedParams(frames=1, dissected=dissected)  # type: ignore[arg-type]
    assert Separated(params).check(rig.runtime).values["boundary_points"] == 31


def toward_the_forceps(t: float, rig: Rig | None) -> Scene:
    """The boundary from the hook (x = 10 mm) to past the forceps (x = -10 mm) and on."""
    scene = make_scene(t, shape="straight", centre=(-0.005, 0.0, 0.095), n_points=31,
                       latency=LATENCY)
    return dataclasses.replace(scene, boundary_points=scene.boundary_points[::-1])


@pytest.mark.parametrize("ahead", [None, "6 mm"])
def test_clearance_ahead_ends_the_round_before_the_forceps_interlock(ahead: str | None) -> None:
    """Twin seeds 28 and 46: the first round ran on toward the forceps until the 5 mm
    interlock cut the energy, a failed round."""
    params = {**FOLLOW, "clear_of": "psm2", "clearance": "8 mm", "dissected": None}
    if ahead is not None:
        params["clearance_ahead"] = ahead
    rig = run(rig_with(one_skill_tree("follow_boundary", params, timeout="30 s"),
                       LiveScenes(toward_the_forceps)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    gap = float(np.linalg.norm(camera_tip(rig, "psm1") - camera_tip(rig, "psm2")))
    if ahead is None:
        assert camera_tip(rig, "psm1")[0] < -0.015  # on past the forceps, to the end
    else:
        assert 0.0055 <= gap < 0.0075


def test_a_gallbladder_that_runs_out_of_the_image_is_not_called_separated() -> None:
    """Twin seed 65: the neck's attachment lay below the image, outside the map; the map's
    evidence was bare and the run was called separated at 91 % cut."""
    tissue = Tissue()
    tissue.freed = True
    base = tissue.__call__

    def cut_off(t: float, rig: Rig | None) -> Scene:
        scene = base(t, rig)
        mask = np.array(scene.masks["gallbladder"])
        mask[-1, 300:340] = True  # the sac reaches the bottom edge
        return dataclasses.replace(scene, masks={"gallbladder": mask})

    rig = with_map(rig_with(one_skill_tree("wait_for_scene", {"min_points": 0}),
                            LiveScenes(cut_off)), DissectionMap(BOUNDARY, cut=BOUNDARY[:16]))
    rig.runtime.refresh_scene()
    separated = Separated(SeparatedParams(min_points=5, frames=1, dissected={}))  # type: ignore[arg-type]
    result = separated.check(rig.runtime)
    assert not result.ok
    assert result.reason.startswith("the gallbladder runs out of the image (40 px at its edge)")
    in_view = serving(tissue, DissectionMap(BOUNDARY, cut=BOUNDARY[:16]))
    again = Separated(SeparatedParams(min_points=5, frames=1, dissected={}))  # type: ignore[arg-type]
    assert again.check(in_view.runtime).ok


def test_a_gallbladder_mapped_with_its_interface_in_view_may_run_out_of_the_image() -> None:
    """Oracle seeds 87 and 90, builtin 87: every attachment cut, the freed sac held by the
    forceps at the image's edge, 40 passes and never called separated. Mapped with both ends of
    the interface in view, every attachment is in the map; the organ has moved off since."""
    tissue = Tissue()
    tissue.freed = True
    base = tissue.__call__

    def cut_off(t: float, rig: Rig | None) -> Scene:
        scene = base(t, rig)
        mask = np.array(scene.masks["gallbladder"])
        mask[-1, 300:340] = True
        return dataclasses.replace(scene, masks={"gallbladder": mask})

    rig = with_map(rig_with(one_skill_tree("wait_for_scene", {"min_points": 0}),
                            LiveScenes(cut_off)),
                   DissectionMap(BOUNDARY, cut=BOUNDARY[:16], interface_in_view=True))
    rig.runtime.refresh_scene()
    separated = Separated(SeparatedParams(min_points=5, frames=1, dissected={}))  # type: ignore[arg-type]
    result = separated.check(rig.runtime)
    assert result.ok, result.reason
    assert result.values["gallbladder_at_image_edge_px"] == 40


def _tool_beyond_the_end(gap_px: int) -> np.ndarray:
    """An instrument's pixels (a 16 px square) ``gap_px`` past the uncut end of the map, along
    the boundary's image direction."""
    tool = np.zeros(SHAPE, dtype=bool)
    uv = BOUNDARY[-2:, :2] / BOUNDARY[-2:, 2:3] * 600.0 + [320.0, 256.0]
    ahead = (uv[1] - uv[0]) / np.linalg.norm(uv[1] - uv[0])
    u, v = (uv[1] + ahead * (gap_px + 8)).astype(int)
    tool[v - 8:v + 8, u - 8:u + 8] = True
    return tool


@pytest.mark.parametrize(("gap_px", "unseen", "separated"), [(20, 1, True), (12, 2, True),
                                                             (6, 3, False), (0, 4, False)])
def test_an_instrument_beside_the_maps_end_does_not_bar_separation(
        gap_px: int, unseen: int, separated: bool) -> None:
    # Oracle seed 87 (seventh evaluation): every attachment cut, one of 114 uncut map points
    # never seen clear of instruments (which instrument was not diagnosed), 40 passes and
    # never called separated. Within the 3 mm margin of only a point or two, an instrument
    # lies beside the end; over an attachment it hides the several points of its stretch.
    tissue = Tissue()
    tissue.freed = True
    tissue.tool_over = _tool_beyond_the_end(gap_px)
    rig = serving(tissue, DissectionMap(BOUNDARY, cut=BOUNDARY[:16]))
    check = Separated(SeparatedParams(min_points=5, frames=1, dissected={}))  # type: ignore[arg-type]
    next_scene(rig)
    result = check.check(rig.runtime)
    assert result.values["uncut_unseen"] == unseen
    assert result.ok is separated, result.reason


# ------------------------------------------------- what is left beside the forceps: regrasp


def test_attached_boundary_clear_of_the_forceps_counts_only_where_a_round_can_start() -> None:
    """The round's start keeps 8 mm from the forceps (dissect_round.yaml): attached points all
    within 8 mm of it mean no round can start (the fossa twin, seeds 2003, 2004)."""
    scene = toward_the_forceps(0.0, None)
    points = scene.boundary_points  # x from 10 mm to -20 mm; the forceps at x = -10 mm
    clear = AttachedBoundary(AttachedBoundaryParams(
        min_points=3, clear_of="psm2", clearance=0.008))  # type: ignore[arg-type]
    rig = with_map(rig_with(one_skill_tree("wait_for_scene", {"min_points": 0}),
                            LiveScenes(toward_the_forceps)), DissectionMap(points))
    rig.runtime.refresh_scene()
    result = clear.check(rig.runtime)
    assert result.ok, result.reason
    assert result.values["clear_points"] >= 10  # x from 10 mm to -2 mm, and -18 mm on
    # cut over but for x = -17 ... -3 mm: what is left lies within 7 mm of the forceps
    cut = points[np.abs(points[:, 0] + 0.010) > 0.0075]
    rig = with_map(rig_with(one_skill_tree("wait_for_scene", {"min_points": 0}),
                            LiveScenes(toward_the_forceps)), DissectionMap(points, cut=cut))
    rig.runtime.refresh_scene()
    result = clear.check(rig.runtime)
    assert not result.ok
    left = result.values["attached_points"]
    assert left == 13  # x = -16 ... -4 mm: more than 1 mm (cut_radius) from the cut
    assert result.values["clear_points"] == 0
    assert result.reason == (f"0 of {left} boundary points that may still be attached lie "
                             "8 mm clear of psm2 (< 3)")
    # without clear_of the same points are something left to cut
    assert AttachedBoundary(AttachedBoundaryParams(min_points=3)).check(rig.runtime).ok


def test_approach_grasp_away_goes_to_the_skeleton_far_from_what_is_left() -> None:
    params = {"arm": "psm2", "target": "grasp_away", "along": "+z", "speed": "5 mm/s",
              "dissected": {}}
    scene = make_scene(0.0, shape="curved")  # boundary x -15 ... 15 mm, skeleton 10 mm aside
    points = scene.boundary_points
    uncut = points[:, 0] < -0.010  # only the first 5 mm of the boundary is left
    rig = with_map(rig_with(one_skill_tree("approach", params)),
                   DissectionMap(points, cut=points[~uncut]))
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    tip = camera_tip(rig, "psm2")
    skeleton = scene.skeleton_points
    assert np.linalg.norm(skeleton - tip, axis=1).min() < 6e-4  # on the skeleton
    assert tip[0] > 0.005  # its far half
    left = np.linalg.norm(points[uncut] - tip, axis=1).min()
    assert left >= 0.015  # min_away
    farthest = np.linalg.norm(skeleton[:, None] - points[uncut][None], axis=2).min(axis=1).max()
    assert left == pytest.approx(farthest - 0.005, abs=1.5e-3)  # end_margin, 1.6 mm spacing


def test_approach_grasp_away_fails_where_nothing_is_far_enough() -> None:
    params = {"arm": "psm2", "target": "grasp_away", "along": "+z", "dissected": {}}
    rig = run(rig_with(one_skill_tree("approach", params)))  # no map: the whole boundary left
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith(
        "no target: grasp_away (the skeleton's farthest point lies 10.")
    assert rig.arms["psm2"].servo_goals == []  # nothing moved


def test_grasp_away_clear_says_whether_the_sac_offers_a_grasp_far_from_what_is_left() -> None:
    points = make_scene(0.0, shape="curved").boundary_points  # x -15 ... 15 mm
    clear = GraspAwayClear(GraspAwayClearParams(
        end_margin=0.005, min_away=0.015))  # type: ignore[arg-type]
    uncut = points[:, 0] < -0.010
    rig = with_map(rig_with(one_skill_tree("wait_for_scene", {"min_points": 0})),
                   DissectionMap(points, cut=points[~uncut]))
    rig.runtime.refresh_scene()
    result = clear.check(rig.runtime)
    assert result.ok, result.reason
    assert result.values["clearance_mm"] >= 15.0
    # the middle left: the skeleton's ends lie 14 mm from it, 10 mm aside and 10 mm along
    middle = np.abs(points[:, 0]) < 0.004
    rig = with_map(rig_with(one_skill_tree("wait_for_scene", {"min_points": 0})),
                   DissectionMap(points, cut=points[~middle]))
    rig.runtime.refresh_scene()
    result = clear.check(rig.runtime)
    assert not result.ok
    assert result.reason.startswith("no grasp away from what is left: the skeleton's farthest "
                                    "point lies 1")
    assert result.values["clearance_mm"] < 15.0
