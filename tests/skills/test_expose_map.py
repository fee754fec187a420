"""``expose_map``: tug the held sac off where it was attached, in steps; keep the tug where it
shows boundary to cut, go back where it shows none (a freed sac and one held by a slack strand
come off the map alike)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import numpy as np
import pytest

from executive.supervisor import RunState
from executive.testing import Rig
from executive.testing.harness import RIG_REGISTRATIONS
from perception.scene import Scene
from skills.conditions import Separated, SeparatedParams
from skills.dissection_map import DissectionMap
from skills.expose_map import ExposeMapParams
from tests.skills.kit import (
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
from tests.skills.test_dissection_skills import BOUNDARY, PROJECTION, SHAPE, boundary_here, with_map

#: Every attachment cut but the last 15 map points' stretch, which the hook's trace missed:
#: the map's uncut points are BOUNDARY[16:] (builtin seed 136's end, in miniature).
HALF_CUT = DissectionMap(BOUNDARY, cut=BOUNDARY[:16])
TUG = {"arm": "psm2", "step": "2 mm", "distance": "8 mm", "speed": "5 mm/s"}


def pulled(rig: Rig | None, start: np.ndarray) -> float:
    return 0.0 if rig is None else float(np.linalg.norm(camera_tip(rig, "psm2") - start))


def band(points: np.ndarray, below: float, above: float) -> np.ndarray:
    """Gallbladder pixels from ``below`` to ``above`` metres along camera y about ``points``."""
    mask = np.zeros(SHAPE, dtype=bool)
    for y in np.arange(below, above + 1e-9, 0.0005):
        uv = (points[:, :2] + [0.0, y]) / points[:, 2:3] * 600.0 + [320.0, 256.0]
        for u, v in uv.astype(int):
            if 0 <= v < SHAPE[0] and 0 <= u < SHAPE[1]:
                mask[v, u] = True
    return mask


class Sac:
    """The freed sac lying over the map's uncut stretch: it covers from 6 mm on the far side of
    where the boundary was attached to 1 mm past it, and the Scene's boundary is its far edge
    (6 mm off the map: not "in place"). The sac moves ``follows`` of the forceps' tug along
    camera −y (0: held where it lies). With ``reveals`` the map's stretch shows as boundary
    once the sac has moved 3 mm (attachments the sac had hidden)."""

    def __init__(self, follows: float, *, reveals: bool = False) -> None:
        self.follows = follows
        self.reveals = reveals
        self.start: np.ndarray | None = None

    def __call__(self, t: float, rig: Rig | None) -> Scene:
        scene = boundary_here(t, rig)
        if rig is not None and self.start is None:
            self.start = camera_tip(rig, "psm2")
        shift = self.follows * (pulled(rig, self.start) if self.start is not None else 0.0)
        edge = BOUNDARY + [0.0, -0.006 - shift, 0.0]
        boundary = edge
        if self.reveals and shift > 0.003:
            boundary = np.vstack([edge, BOUNDARY[16:]])
        return dataclasses.replace(
            scene, boundary_points=boundary, projection=PROJECTION,
            masks={"gallbladder": band(BOUNDARY, -0.006 - shift, 0.001 - shift)},
            instrument_mask=np.zeros(SHAPE, dtype=bool))


def exposing(sac: Callable[[float, Rig | None], Scene], params: dict[str, object] | None = None,
             dissection: DissectionMap = HALF_CUT, tree: str | None = None) -> Rig:
    rig = with_map(rig_with(tree or one_skill_tree("expose_map", params or TUG),
                            LiveScenes(sac)), dissection)
    rig.arms["psm2"].jaw.holding_tissue = True
    return rig


def deepest_tug(rig: Rig, start: np.ndarray) -> float:
    """How far from ``start`` (camera frame) the furthest goal the forceps was sent to lies."""
    to_camera = RIG_REGISTRATIONS["psm2"].inverse()
    return max(float(np.linalg.norm(to_camera.apply(goal.position) - start))
               for goal in rig.arms["psm2"].servo_goals)


def test_a_sac_that_comes_off_the_map_with_nothing_to_cut_is_put_back() -> None:
    """Builtin twin seed 107: kept, such a tug had the run called separated with one of 11
    attachments holding: a vertex on a slack strand swings off the map as a freed one does."""
    sac = Sac(follows=1.0)
    rig = run(exposing(sac))
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    # in 2 mm steps, and no further than the map needed: 1 mm of sac past the points plus the
    # 3 mm margin is off at the third step
    assert detail.startswith("tugged 6.0 mm along -z: the sac came off the map (0 of 15 uncut "
                             "map points under gallbladder")
    assert "before: 15 of 15 uncut map points under gallbladder" in detail
    assert detail.endswith("not kept; went back to where it started")
    assert sac.start is not None
    assert abs(deepest_tug(rig, sac.start) - 0.006) < 1e-6
    assert pulled(rig, sac.start) < 3e-4


def test_a_tug_never_makes_the_map_bare_for_separated() -> None:
    """``separated`` decides from the Scenes; the tug leaves it the Scene it found."""
    rig = run(exposing(Sac(follows=1.0)))
    by_map = Separated(SeparatedParams(min_points=3, frames=1, dissected={}))  # type: ignore[arg-type]
    rig.clock.advance(0.1)
    rig.runtime.refresh_scene()
    result = by_map.check(rig.runtime)
    assert not result.ok
    assert result.values["uncut_covered"] == 15


def test_an_undone_tug_is_not_tried_again_until_energy_went_somewhere_new() -> None:
    rig, _ = three_tugs("16 mm", follows=1.0, reveals=False, cut_more_before_third=True)
    details = ends(rig)
    assert details[0].startswith("tugged 6.0 mm along -z: the sac came off the map")
    assert details[1] == ("tugged and undone since the last energy went anywhere new: the same "
                          "sac on the same map shows the same")
    assert details[2].startswith("tugged 6.0 mm along -z: the sac came off the map")


def test_a_sac_held_where_it_lies_goes_back_and_fails() -> None:
    sac = Sac(follows=0.0)
    rig = run(exposing(sac))
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("tugged 8.0 mm along -z, the sac stayed over the map (15 of 15")
    assert detail.endswith("held there, or not moved by the tug; went back to where it started")
    assert sac.start is not None
    assert abs(deepest_tug(rig, sac.start) - 0.008) < 1e-6  # the whole distance, in steps
    assert pulled(rig, sac.start) < 3e-4  # the tension as it found it


def test_a_tug_that_shows_attachments_to_cut_is_kept_for_the_round() -> None:
    """Builtin 107, oracle 90: the last attachments under the sac, nothing visible to cut."""
    sac = Sac(follows=1.0, reveals=True)
    rig = run(exposing(sac))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    detail = end_of(rig)["detail"]
    assert "boundary that may still be attached came into view" in detail
    assert detail.startswith("tugged 4.0 mm")  # the first look after 3 mm of sac motion


def test_nothing_moves_while_boundary_to_cut_is_in_view() -> None:
    sac = Sac(follows=1.0)

    def edge_in_place(t: float, rig: Rig | None) -> Scene:
        return dataclasses.replace(sac(t, rig), boundary_points=BOUNDARY)

    rig = run(exposing(edge_in_place))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("nothing to expose: boundary that may still be "
                                            "attached is in view (15 of 15")
    assert not rig.arms["psm2"].servo_goals


def test_nothing_moves_when_the_sac_is_off_the_map_already() -> None:
    sac = Sac(follows=1.0)

    def beside(t: float, rig: Rig | None) -> Scene:
        return dataclasses.replace(sac(t, rig),
                                   masks={"gallbladder": band(BOUNDARY, -0.012, -0.006)})

    rig = run(exposing(beside))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("nothing to expose: the sac is off the map (0 of 15")
    assert not rig.arms["psm2"].servo_goals


def test_empty_jaws_tug_nothing() -> None:
    rig = exposing(Sac(follows=1.0))
    rig.arms["psm2"].jaw.holding_tissue = False
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("nothing held to tug: jaw")
    assert not rig.arms["psm2"].servo_goals


def test_without_a_map_there_is_nothing_to_expose() -> None:
    rig = rig_with(one_skill_tree("expose_map", TUG), LiveScenes(Sac(follows=1.0)))
    rig.arms["psm2"].jaw.holding_tissue = True
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"] == "no attached map: nothing to expose"


def test_a_stale_scene_moves_nothing() -> None:
    rig = with_map(rig_with(one_skill_tree("expose_map", TUG), LiveScenes(stale(), tips=False)),
                   HALF_CUT)
    rig.arms["psm2"].jaw.holding_tissue = True
    run(rig)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("no fresh Scene")
    assert not rig.arms["psm2"].servo_goals


def three_tugs(max_kept: str, *, follows: float = 1.0, reveals: bool = True,
               cut_more_before_third: bool = False) -> tuple[Rig, Sac]:
    """Three activations of one node; the sac lies over the map again before each (it slid
    back, or what the tug uncovered was cut). With ``cut_more_before_third`` energy has gone
    somewhere new (the trace grew) before the third."""
    leaf = {"skill": "expose_map", "name": "under_test", "params": {**TUG, "max_kept": max_kept}}
    tree = json.dumps({"name": "t", "version": 1, "root": {"repeat": {
        "name": "again", "count": 3,
        "child": {"force_success": {"child": {"timeout": {"duration": "30 s", "child": leaf}}}}}}})
    sac = Sac(follows=follows, reveals=reveals)
    rig = exposing(sac, tree=tree)
    rig.start()
    for ended in (1, 2):
        rig.tick_until(lambda r, n=ended: len(ends(r)) == n, max_ticks=1500)
        sac.start = camera_tip(rig, "psm2")  # over the map again, wherever the forceps stands
        if ended == 2 and cut_more_before_third:
            with_map(rig, DissectionMap(BOUNDARY, cut=BOUNDARY[:17]))
    rig.tick_until(lambda r: r.state.terminal, max_ticks=1500)
    return rig, sac


def ends(rig: Rig) -> list[str]:
    return [str(e["detail"]) for e in rig.named("node.end")
            if str(e["node"]).endswith("under_test")]


def test_the_tugs_kept_over_the_run_are_bounded() -> None:
    """Each kept tug adds tension: with max_kept 8 mm two 4 mm tugs that showed boundary to cut
    are kept, and the third activation moves nothing."""
    rig, _ = three_tugs("8 mm")
    details = ends(rig)
    assert details[0].startswith("tugged 4.0 mm")
    assert "4.0 mm of tugs kept" in details[0]
    assert details[1].startswith("tugged 4.0 mm")
    assert "8.0 mm of tugs kept" in details[1]
    assert details[2] == "the tugs kept add up to 8.0 mm of max_kept 8.0 mm: no more tension"


def test_a_tug_goes_no_further_than_what_is_left_of_max_kept() -> None:
    rig, sac = three_tugs("6 mm")
    details = ends(rig)
    assert details[0].startswith("tugged 4.0 mm")
    # 2 mm left: not enough to show the stretch, so back to where the second tug started
    assert details[1].startswith("tugged 2.0 mm along -z, the sac stayed over the map")
    assert sac.start is not None
    assert pulled(rig, sac.start) < 3e-4


def test_a_preempted_tug_holds_the_arm() -> None:
    rig = exposing(Sac(follows=0.0), tree=preempted_tree("expose_map", TUG, after="0.5 s"))
    run(rig)
    assert safe_stops(rig)
    assert rig.arms["psm2"].commands[-1].kind == "hold"


def test_a_step_longer_than_the_distance_is_refused() -> None:
    with pytest.raises(ValueError, match=r"step .* is longer than distance"):
        ExposeMapParams.model_validate({"arm": "psm2", "step": "5 mm", "distance": "4 mm"})
