"""Metrics as the paper defines them (Table IV)."""

from __future__ import annotations

import numpy as np
import pytest

from executive.metrics import MetricsCollector, RoundRecord, spline_rmse
from executive.testing import Rig, make_scene


def curve(n: int = 200) -> np.ndarray:
    x = np.linspace(-0.02, 0.02, n)
    return np.column_stack([x, 0.002 * np.sin(x / 0.01), np.full(n, 0.1)])


def test_points_on_a_smooth_curve_have_almost_no_rmse() -> None:
    rmse = spline_rmse(curve())
    assert rmse is not None
    assert rmse < 2e-5


def test_scatter_about_the_curve_is_what_the_rmse_measures() -> None:
    rng = np.random.default_rng(0)
    sigma = 3e-4
    points = np.concatenate([curve() + rng.normal(0, sigma, (200, 3)) for _ in range(5)])
    rmse = spline_rmse(points)
    # The distance across the curve: the two cross axes' scatter, not the one along it.
    assert rmse == pytest.approx(sigma * np.sqrt(2), rel=0.15)


def test_too_few_points_give_no_rmse_rather_than_a_number() -> None:
    assert spline_rmse(curve(5)) is None
    assert spline_rmse(np.full((20, 3), np.nan)) is None


def test_rounds_are_recorded_with_duration_distance_and_boundary_samples() -> None:
    rig = Rig.from_yaml("""
name: t
version: 1
root:
  repeat:
    count: 2
    child:
      timeout:
        duration: 5 s
        child: {skill: move_to, params: {arm: psm1, target: [14 mm, 0, 95 mm], speed: 5 mm/s}}
""")
    metrics = MetricsCollector(rig.runtime)
    rig.runner.on_tick = lambda _runner: metrics.on_tick()
    rig.start().tick_until(lambda r: r.state.terminal)
    summary = metrics.summary(rig.state.value, rig.supervisor.operator_interventions)
    assert summary["rounds"] == 2
    first, second = summary["per_round"]
    assert first["distance_mm"] == pytest.approx(4.0, abs=0.6)  # 10 mm -> 14 mm
    assert second["distance_mm"] < 0.6  # already there on the second pass
    assert first["duration_s"] > second["duration_s"]
    assert first["boundary_samples"] > 0
    assert summary["separation_fraction"] is None  # no ground truth: no number


def test_a_whole_round_of_dense_scenes_still_gets_an_rmse() -> None:
    # A round records every boundary point of every Scene: tens of thousands of points a hair
    # apart along the axis, on which a spline fitted point by point is ill-posed (scipy's GCV
    # refused 2000 such points). The number must still come out, and be the scatter.
    rng = np.random.default_rng(1)
    sigma = 2e-4
    points = np.concatenate([curve(400) + rng.normal(0, sigma, (400, 3)) for _ in range(50)])
    rmse = spline_rmse(points)
    assert rmse is not None
    assert rmse == pytest.approx(sigma * np.sqrt(2), rel=0.1)


def test_a_boundary_that_moves_during_the_round_is_told_from_a_rough_one() -> None:
    # Every Scene sees a smooth boundary, but halfway through the round it lies 3 mm across
    # from where it was (the twin's freed edge springing back as attachments are cut): the
    # paper's pooled RMSE takes the move (±1.5 mm about the mean), the per-Scene figure does not.
    shift = np.array([0.0, 0.003, 0.0])
    scenes = [curve() for _ in range(10)] + [curve() + shift for _ in range(10)]
    summary = RoundRecord(1, "round", 0.0, boundary_points=scenes).summary()
    assert summary["rmse_mm"] == pytest.approx(1.5, rel=0.05)
    assert summary["scene_rmse_mm"] < 0.02
    rough = RoundRecord(2, "round", 0.0, boundary_points=[
        curve() + np.random.default_rng(k).normal(0, 2e-4, (200, 3)) for k in range(5)]).summary()
    assert rough["scene_rmse_mm"] == pytest.approx(rough["rmse_mm"], rel=0.15)


def test_the_cut_rmse_pools_only_the_scenes_seen_while_cutting() -> None:
    # The round's first Scenes see the boundary 3 mm across from where the cut then sees it
    # (a tug of the sac before the cut, say): the round's pool takes the move, the cut's not.
    still = [curve() for _ in range(10)]
    summary = RoundRecord(1, "round", 0.0,
                          boundary_points=[curve() + [0.0, 0.003, 0.0] for _ in range(10)] + still,
                          cut_boundary_points=still).summary()
    assert summary["rmse_mm"] == pytest.approx(1.5, rel=0.05)
    assert summary["cut_rmse_mm"] < 0.02
    assert RoundRecord(2, "round", 0.0, boundary_points=still).summary()["cut_rmse_mm"] is None


def test_the_cut_is_timed_and_measured_apart_from_the_rest_of_the_round() -> None:
    # The paper's distance and duration are those of the dissection; a pass of a repeat also
    # moves the hook to where the cut starts. Here 4 mm to the start, then a 2 mm cut at
    # 1 mm/s with energy requested throughout.
    rig = Rig.from_yaml("""
name: t
version: 1
root:
  repeat:
    count: 1
    child:
      sequence:
        children:
          - timeout:
              duration: 5 s
              child: {skill: move_to, params: {arm: psm1, target: [14 mm, 0, 95 mm],
                                               speed: 5 mm/s, tolerance: 0.05 mm}}
          - guard:
              energy: true
              conditions: [{condition: arm_ready, params: {arm: psm1}}]
              child:
                parallel:
                  policy: one
                  children:
                    - timeout:
                        duration: 10 s
                        child: {skill: move_to, params: {arm: psm1,
                                target: [14 mm, 2 mm, 95 mm], speed: 1 mm/s,
                                tolerance: 0.05 mm}}
                    - skill: energize
                      params: {mode: cut, max_on: 5 s}
""", scenes=lambda t: make_scene(t, shape="curved",
                                 # the boundary lies 3 mm across while the hook moves to it
                                 centre=(0.0, 0.003 if t < 0.5 else 0.0, 0.1)))
    metrics = MetricsCollector(rig.runtime)
    rig.runner.on_tick = lambda _runner: metrics.on_tick()
    rig.start().tick_until(lambda r: r.state.terminal)
    assert rig.energy.stats.total_on > 1.0  # energy flowed during the cut (1 s activations)
    summary = metrics.summary(rig.state.value, 0)
    (round_,) = summary["per_round"]
    assert round_["distance_mm"] == pytest.approx(6.0, abs=0.3)
    assert round_["cut_distance_mm"] == pytest.approx(2.0, abs=0.2)
    assert round_["cut_s"] == pytest.approx(2.0, abs=0.3)
    assert round_["duration_s"] > round_["cut_s"] + 0.5
    assert round_["rmse_mm"] > 0.5  # the move before the cut
    assert round_["cut_rmse_mm"] < 0.05  # the cut saw one boundary
    assert summary["mean_cut_rmse_mm"] == round_["cut_rmse_mm"]


def test_the_followed_rmse_pools_only_what_the_hook_followed() -> None:
    # Without a skill that follows the boundary there is no followed figure, never one made
    # up from the Scene's boundary.
    still = [curve() for _ in range(10)]
    moved = [curve() + [0.0, 0.003, 0.0] for _ in range(10)]
    summary = RoundRecord(1, "round", 0.0, boundary_points=moved + still,
                          followed_points=still).summary()
    assert summary["rmse_mm"] == pytest.approx(1.5, rel=0.05)
    assert summary["followed_rmse_mm"] < 0.02
    assert RoundRecord(2, "round", 0.0, boundary_points=still).summary()[
        "followed_rmse_mm"] is None
