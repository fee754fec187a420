"""The paper's online target selection, on synthetic boundaries (pure functions)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skills.boundary_targets import (
    angle_between,
    boundary_direction,
    distance_to_boundary,
    first_target,
    grasp_away_from,
    select_next_target,
    target_problem,
)

LOOK, MIN_D, CONE = 0.01, 0.001, math.radians(60.0)


def straight(n: int = 31, length: float = 0.03) -> np.ndarray:
    x = np.linspace(0.0, length, n)
    return np.column_stack([x, np.zeros(n), np.full(n, 0.1)])


def arc(n: int = 41, radius: float = 0.02, span: float = math.pi / 2) -> np.ndarray:
    a = np.linspace(0.0, span, n)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a), np.full(n, 0.1)])


def pick(boundary: np.ndarray, tip: np.ndarray, direction: np.ndarray):  # type: ignore[no-untyped-def]
    return select_next_target(boundary, tip, direction, lookahead=LOOK, min_distance=MIN_D,
                              cone=CONE)


def test_first_target_is_the_first_point_of_the_clockwise_order() -> None:
    b = straight()
    assert np.allclose(first_target(b), b[0])
    assert first_target(np.zeros((0, 3))) is None
    with_nan = b.copy()
    with_nan[0] = np.nan
    assert np.allclose(first_target(with_nan), b[1])  # a NaN point is no target


def test_straight_boundary_takes_the_furthest_point_within_one_centimetre() -> None:
    b = straight()  # 1 mm spacing
    choice = pick(b, b[0], np.array([1.0, 0.0, 0.0]))
    assert choice is not None
    assert choice.index == 10
    assert choice.distance == pytest.approx(0.01)


def test_round_ends_when_no_point_lies_more_than_min_distance_ahead() -> None:
    b = straight()
    assert pick(b, b[-1], np.array([1.0, 0.0, 0.0])) is None
    # the points behind are not "ahead": they never restart the round
    assert pick(b, b[-1] + [0.0005, 0, 0], np.array([1.0, 0.0, 0.0])) is None


def test_curved_boundary_target_stays_on_the_curve_ahead() -> None:
    b = arc()  # counter-clockwise quarter circle, 0.785 mm spacing
    tip = b[0]
    tangent = np.array([0.0, 1.0, 0.0])
    choice = pick(b, tip, tangent)
    assert choice is not None
    assert choice.distance <= LOOK
    assert choice.angle <= CONE
    assert choice.index > 5
    # the chord to the furthest point within 1 cm turns less than 60° off the tangent
    assert angle_between(choice.point - tip, tangent) < math.radians(20.0)


def test_a_gap_within_lookahead_is_stepped_over_a_wider_one_ends_the_round() -> None:
    b = straight()
    narrow = np.delete(b, range(3, 7), axis=0)  # 5 mm hole starting 3 mm ahead
    choice = pick(narrow, b[0], np.array([1.0, 0.0, 0.0]))
    assert choice is not None
    assert choice.distance == pytest.approx(0.01)
    wide = np.delete(b, range(1, 20), axis=0)  # nothing from 1 mm to 19 mm
    assert pick(wide, b[0], np.array([1.0, 0.0, 0.0])) is None


def test_reversed_order_gives_the_same_target_for_the_same_motion() -> None:
    b = arc()
    tip, direction = b[10], b[11] - b[9]
    forward = pick(b, tip, direction)
    backward = pick(b[::-1], tip, direction)
    assert forward is not None
    assert backward is not None
    assert np.allclose(forward.point, backward.point)
    # ... while the first target follows the order it is given
    assert np.allclose(first_target(b[::-1]), b[-1])


def test_boundary_direction_follows_motion_or_the_order() -> None:
    b = straight()
    assert np.allclose(boundary_direction(b, b[5], radius=LOOK), [1.0, 0.0, 0.0])
    assert np.allclose(boundary_direction(b[::-1], b[5], radius=LOOK), [-1.0, 0.0, 0.0])
    reverse = boundary_direction(b, b[5], radius=LOOK, reference=[-1.0, 0.2, 0.0])
    assert np.allclose(reverse, [-1.0, 0.0, 0.0])
    assert boundary_direction(b[:1], b[0], radius=LOOK) is None


def test_target_check_refuses_far_and_sideways_targets_with_the_values() -> None:
    tip = np.array([0.0, 0.0, 0.1])
    along = np.array([1.0, 0.0, 0.0])
    kwargs = {"max_distance": 0.01, "max_angle": math.radians(60.0), "min_check_distance": 0.001}
    assert target_problem(tip, tip + [0.008, 0.002, 0], along, **kwargs) is None
    far = target_problem(tip, tip + [0.012, 0, 0], along, **kwargs)
    assert far is not None
    assert "12.0 mm" in far
    assert "10.0 mm" in far
    side = target_problem(tip, tip + [0.002, 0.005, 0], along, **kwargs)
    assert side is not None
    assert "68°" in side
    behind = target_problem(tip, tip - [0.005, 0, 0], along, **kwargs)
    assert behind is not None
    assert "180°" in behind
    # being reached: no direction to judge
    assert target_problem(tip, tip + [0, 0.0005, 0], along, **kwargs) is None
    # follow_boundary starts the direction test at 2 mm: a target 1.5 mm off at 70° (depth lag
    # near the end of the boundary, twin seed 12) passes, the same at 3 mm does not
    near = {**kwargs, "min_check_distance": 0.002}
    sideways = np.array([np.cos(math.radians(70.0)), 0.0, np.sin(math.radians(70.0))])
    assert target_problem(tip, tip + 0.0015 * sideways, along, **near) is None
    assert target_problem(tip, tip + 0.003 * sideways, along, **near) is not None


def test_distance_to_boundary_uses_segments_but_not_across_gaps() -> None:
    b = np.array([[0.0, 0.0, 0.1], [0.002, 0.0, 0.1], [0.012, 0.0, 0.1]])
    p = np.array([0.001, 0.0005, 0.1])
    assert distance_to_boundary(b, p) == pytest.approx(0.0005)
    q = np.array([0.007, 0.0005, 0.1])  # above the 10 mm gap
    assert distance_to_boundary(b, q, max_gap=0.003) == pytest.approx(
        math.hypot(0.005, 0.0005))
    assert distance_to_boundary(b, q) == pytest.approx(0.0005)
    assert distance_to_boundary(np.zeros((0, 3)), p) == math.inf


coordinate = st.floats(-0.02, 0.02, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(
    points=st.lists(st.tuples(coordinate, coordinate, coordinate), min_size=1, max_size=40),
    tip=st.tuples(coordinate, coordinate, coordinate),
    direction=st.tuples(coordinate, coordinate, coordinate),
)
def test_property_chosen_target_is_within_lookahead_and_cone_never_behind(
    points: list[tuple[float, float, float]],
    tip: tuple[float, float, float],
    direction: tuple[float, float, float],
) -> None:
    b = np.asarray(points)
    d = np.asarray(direction)
    choice = pick(b, np.asarray(tip), d)
    if np.linalg.norm(d) < 1e-12:
        assert choice is None
        return
    offsets = b - np.asarray(tip)
    distances = np.linalg.norm(offsets, axis=1)
    if choice is None:
        # nothing qualified: every point is too close, too far or outside the cone
        for offset, dist in zip(offsets, distances, strict=True):
            assert (dist <= MIN_D or dist > LOOK
                    or angle_between(offset, d) > CONE - 1e-9)
        return
    assert MIN_D < choice.distance <= LOOK
    assert choice.angle <= CONE + 1e-9
    assert float((choice.point - np.asarray(tip)) @ d) > 0  # never behind
    # the furthest of the qualifying points
    qualifying = [dist for offset, dist in zip(offsets, distances, strict=True)
                  if MIN_D < dist <= LOOK and angle_between(offset, d) <= CONE - 1e-9]
    assert all(choice.distance >= q - 1e-12 for q in qualifying)
    # the order of the points does not matter
    again = pick(b[::-1], np.asarray(tip), d)
    assert again is not None
    assert again.distance == pytest.approx(choice.distance)


def test_a_round_does_not_start_on_a_short_fragment_before_a_gap() -> None:
    line = np.column_stack([np.linspace(0.0, 0.03, 61), np.zeros(61), np.full(61, 0.1)])
    stray = np.array([[-0.016, 0.0, 0.1], [-0.0155, 0.0, 0.1]])  # 0.5 mm long, 15.5 mm off
    start = first_target(np.concatenate([stray, line]))
    assert start is not None
    assert np.allclose(start, line[0])
    # A long enough leading run is where the round starts, gap or not.
    lead = np.column_stack([np.linspace(-0.02, -0.015, 11), np.zeros(11), np.full(11, 0.1)])
    start = first_target(np.concatenate([lead, line]))
    assert start is not None
    assert np.allclose(start, lead[0])
    # Only fragments: the first point, rather than no target at all.
    start = first_target(stray)
    assert start is not None
    assert np.allclose(start, stray[0])


# ---------------------------------------------------------------------------- grasp_away_from

#: A sac's skeleton along x from -30 to 30 mm, 10 mm beside its boundary (y = 0).
SKELETON = np.column_stack([np.linspace(-0.03, 0.03, 121), np.full(121, -0.01), np.full(121, 0.1)])


def test_the_grasp_away_lies_at_the_far_end_stepped_back_from_it() -> None:
    left = np.column_stack([np.linspace(-0.03, -0.024, 13), np.zeros(13), np.full(13, 0.1)])
    choice = grasp_away_from(SKELETON, left, end_margin=0.005, min_clearance=0.015)
    assert choice.point is not None
    assert choice.reason is None
    # the far end (x = 30 mm) is 54.9 mm from what is left; 5 mm nearer it, on the skeleton
    farthest = math.hypot(0.054, 0.01)
    assert choice.clearance == pytest.approx(farthest - 0.005, abs=5e-4)  # 0.5 mm spacing
    assert choice.point[0] == pytest.approx(0.0249, abs=6e-4)
    assert np.any(np.all(np.isclose(SKELETON, choice.point), axis=1))
    # the skeleton's order does not matter
    again = grasp_away_from(SKELETON[::-1], left, end_margin=0.005, min_clearance=0.015)
    assert again.point is not None
    assert np.allclose(again.point, choice.point)


def test_no_grasp_away_when_the_whole_skeleton_lies_near_what_is_left() -> None:
    left = np.column_stack([np.linspace(-0.03, 0.03, 61), np.zeros(61), np.full(61, 0.1)])
    choice = grasp_away_from(SKELETON, left, end_margin=0.005, min_clearance=0.015)
    assert choice.point is None
    assert choice.clearance == pytest.approx(0.01, abs=1e-4)
    assert choice.reason == ("the skeleton's farthest point lies 10.0 mm from what is left (61 "
                             "points across 60.0 mm); a grasp needs 15.0 mm after a 5.0 mm step "
                             "back from the skeleton's end")


@pytest.mark.parametrize(("skeleton", "left", "reason"), [
    (np.full((3, 3), np.nan), SKELETON[:2], "no skeleton points"),
    (SKELETON, np.zeros((0, 3)), "nothing left to cut to grasp away from"),
])
def test_no_grasp_away_without_a_skeleton_or_anything_left(
        skeleton: np.ndarray, left: np.ndarray, reason: str) -> None:
    choice = grasp_away_from(skeleton, left, end_margin=0.005, min_clearance=0.015)
    assert choice.point is None
    assert choice.reason == reason


def test_a_sparse_skeleton_gives_the_point_nearest_the_step_back() -> None:
    # points 4 mm apart: none lies exactly end_margin nearer than the farthest
    sparse = SKELETON[::8]
    left = np.column_stack([np.linspace(-0.03, -0.024, 13), np.zeros(13), np.full(13, 0.1)])
    choice = grasp_away_from(sparse, left, end_margin=0.003, min_clearance=0.015)
    assert choice.point is not None
    distances = np.linalg.norm(sparse[:, None] - left[None], axis=2).min(axis=1)
    want = distances.max() - 0.003
    assert abs(choice.clearance - want) == pytest.approx(np.abs(distances - want).min())
    assert choice.clearance >= 0.015
