"""The task's conditions, checked against a rig's runtime (its Scene and arms)."""

from __future__ import annotations

import dataclasses

import numpy as np

from executive.motion import MotionLimits, WorkspaceEnvelope
from executive.testing import make_scene
from perception.scene import Scene
from skills.conditions import (
    BoundaryLinear,
    BoundaryLinearParams,
    Holding,
    HoldingParams,
    HookClearOfForceps,
    HookClearOfForcepsParams,
    InWorkspace,
    InWorkspaceParams,
    Separated,
    SeparatedParams,
    TipNearBoundary,
    TipNearBoundaryParams,
)
from tests.skills.kit import LATENCY, LiveScenes, camera_tip, one_skill_tree, rig_with, stale

IDLE = one_skill_tree("wait_for_scene", {"min_points": 0})


def rig_serving(build: object = None, **options: object):  # type: ignore[no-untyped-def]
    rig = rig_with(IDLE, LiveScenes(build) if build else None, **options)  # type: ignore[arg-type]
    rig.runtime.refresh_scene()
    return rig


def test_boundary_linear_reports_the_deviation() -> None:
    curved = rig_serving()
    result = BoundaryLinear(BoundaryLinearParams(max_deviation=0.0005)).check(curved.runtime)
    assert not result.ok
    assert result.values["deviation_mm"] > 0.5
    straight = rig_serving(lambda t, r: make_scene(t, shape="straight", latency=LATENCY))
    assert BoundaryLinear(BoundaryLinearParams()).check(straight.runtime).ok
    old = rig_serving(stale(1.0))
    assert "stale" in BoundaryLinear(BoundaryLinearParams()).check(old.runtime).reason


def test_separated_needs_consecutive_scenes_without_a_boundary() -> None:
    points = {"n": 20}

    def build(t: float, rig: object) -> Scene:
        scene = make_scene(t, latency=LATENCY)
        return dataclasses.replace(scene, boundary_points=scene.boundary_points[: points["n"]])

    rig = rig_serving(build)
    separated = Separated(SeparatedParams(min_points=5, frames=3))
    assert not separated.check(rig.runtime).ok
    points["n"] = 2
    results = []
    for _ in range(3):
        rig.clock.advance(0.1)
        rig.runtime.refresh_scene()
        results.append(separated.check(rig.runtime).ok)
        assert separated.check(rig.runtime).values["frames"] == len(results)  # same Scene: once
    assert results == [False, False, True]
    points["n"] = 20  # a boundary again: the count restarts
    rig.clock.advance(0.1)
    rig.runtime.refresh_scene()
    assert not separated.check(rig.runtime).ok


def test_a_boundary_hidden_by_instruments_is_not_separation() -> None:
    """Twin seed 11: the attachments left lay under the forceps and the hook, the rest of the
    edge beside liver bed; the Scene had no boundary and the run called it separated."""
    hidden = {"fraction": 0.2}

    def build(t: float, rig: object) -> Scene:
        scene = make_scene(t, latency=LATENCY)
        quality = dataclasses.replace(scene.quality,
                                      occluded_contour_fraction=hidden["fraction"])
        return dataclasses.replace(scene, boundary_points=np.zeros((0, 3)), quality=quality)

    rig = rig_serving(build)
    separated = Separated(SeparatedParams(min_points=5, frames=2))
    for _ in range(4):
        rig.clock.advance(0.1)
        rig.runtime.refresh_scene()
        result = separated.check(rig.runtime)
        assert not result.ok
    assert "20 % of the contour hidden by instruments" in result.reason
    hidden["fraction"] = 0.0  # the instruments moved away: the boundary is gone indeed
    for _ in range(2):
        rig.clock.advance(0.1)
        rig.runtime.refresh_scene()
        result = separated.check(rig.runtime)
    assert result.ok


def test_separated_is_never_concluded_from_a_stale_scene() -> None:
    empty = lambda t, r: dataclasses.replace(make_scene(t - 1.0, latency=0.0),  # noqa: E731
                                             boundary_points=np.zeros((0, 3)))
    rig = rig_serving(empty)
    separated = Separated(SeparatedParams(frames=1))
    result = separated.check(rig.runtime)
    assert not result.ok
    assert "stale" in result.reason


def test_tip_near_boundary_measures_the_true_tip_to_the_polyline() -> None:
    far = rig_serving()  # the hook is 5 mm above the boundary plane
    result = TipNearBoundary(TipNearBoundaryParams(arm="psm1")).check(far.runtime)
    assert not result.ok
    assert result.values["distance_mm"] >= 5.0
    near = rig_serving(lambda t, r: make_scene(t, centre=(0.01, 0.001, 0.0955), latency=LATENCY))
    result = TipNearBoundary(TipNearBoundaryParams(arm="psm1")).check(near.runtime)
    assert result.ok, result.reason
    assert 0.0 < result.values["distance_mm"] < 2.0


def test_hook_clear_of_forceps_uses_tools_and_tracked_keypoints() -> None:
    rig = rig_serving()
    clear = HookClearOfForceps(HookClearOfForcepsParams()).check(rig.runtime)
    assert clear.ok
    assert abs(clear.values["distance_mm"] - 20.0) < 1e-9

    def jaw_near_hook(t: float, r: object) -> Scene:
        assert rig_holder  # the forceps' tracked tip 3 mm from the hook
        hook = camera_tip(rig_holder[0], "psm1")
        tracked = make_scene(t, latency=LATENCY, tips={"fbf": hook + [0.003, 0, 0]})
        return dataclasses.replace(make_scene(t, latency=LATENCY), instruments=tracked.instruments)

    rig_holder: list[object] = []
    close = rig_with(IDLE, LiveScenes(jaw_near_hook, tips=False))
    rig_holder.append(close)
    close.runtime.refresh_scene()
    result = HookClearOfForceps(HookClearOfForcepsParams()).check(close.runtime)
    assert not result.ok
    assert abs(result.values["distance_mm"] - 3.0) < 1e-6
    kinematic_only = HookClearOfForceps(HookClearOfForcepsParams(use_tracks=False))
    assert kinematic_only.check(close.runtime).ok


def test_in_workspace() -> None:
    rig = rig_serving()
    assert InWorkspace(InWorkspaceParams(arm="psm1")).check(rig.runtime).ok
    small = MotionLimits(workspace=WorkspaceEnvelope(min_xyz=(-0.005, -0.06, 0.04),
                                                     max_xyz=(0.005, 0.06, 0.16)))
    outside = rig_serving(motion_limits=small)
    result = InWorkspace(InWorkspaceParams(arm="psm1")).check(outside.runtime)
    assert not result.ok
    assert "outside the workspace" in result.reason


def test_tip_near_boundary_counts_the_boundary_just_cut_under_the_hook() -> None:
    cut = {"done": False}

    def build(t: float, r: object) -> Scene:
        scene = make_scene(t, centre=(0.01, 0.0, 0.0955), latency=LATENCY)
        if cut["done"]:  # the stretch under the hook was cut: the boundary now starts 5 mm on
            points = scene.boundary_points
            return dataclasses.replace(scene, boundary_points=points[points[:, 0] > 0.015])
        return scene

    rig = rig_serving(build)
    recent = TipNearBoundary(TipNearBoundaryParams(arm="psm1", recent=0.5))
    newest_only = TipNearBoundary(TipNearBoundaryParams(arm="psm1", recent=0.0))
    assert recent.check(rig.runtime).ok
    assert newest_only.check(rig.runtime).ok
    cut["done"] = True
    for _ in range(3):
        rig.clock.advance(0.1)
        rig.runtime.refresh_scene()
    assert recent.check(rig.runtime).ok  # cut 0.3 s ago: still where the hook should be
    assert not newest_only.check(rig.runtime).ok
    for _ in range(3):
        rig.clock.advance(0.1)
        rig.runtime.refresh_scene()
    result = recent.check(rig.runtime)
    assert not result.ok
    assert result.values["distance_mm"] > 4.0


def test_holding_tells_a_hold_from_jaws_closed_on_nothing() -> None:
    rig = rig_serving()
    jaw = rig.arms["psm2"].jaw  # closed (0°) at the start
    empty = Holding(HoldingParams(arm="psm2")).check(rig.runtime)
    assert not empty.ok
    assert "psm2 holds nothing" in empty.reason
    assert empty.values["effort_nm"] == 0.0
    jaw.holding_tissue = True  # closed on tissue: effort shows
    held = Holding(HoldingParams(arm="psm2")).check(rig.runtime)
    assert held.ok, held.reason
    assert held.values["effort_nm"] > 0.1
    assert "not configured" in Holding(HoldingParams(arm="psm9")).check(rig.runtime).reason
