"""Properties of the pure limit functions (STYLE §5): the step cap can never be exceeded."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from executive.geometry import Pose
from executive.motion import in_envelope, limit_step

coordinate = st.floats(-0.2, 0.2, allow_nan=False)
xyz = st.tuples(coordinate, coordinate, coordinate)
rotvec = st.tuples(*(st.floats(-3.0, 3.0, allow_nan=False),) * 3)
cap = st.floats(0.0, 0.01, allow_nan=False)
angle_cap = st.floats(0.0, math.pi, allow_nan=False)


@given(xyz, rotvec, xyz, rotvec, cap, angle_cap)
def test_step_never_exceeds_either_cap(
    p0: tuple[float, float, float], r0: tuple[float, float, float],
    p1: tuple[float, float, float], r1: tuple[float, float, float],
    max_step: float, max_angle: float,
) -> None:
    current, goal = Pose.from_rotvec(p0, r0), Pose.from_rotvec(p1, r1)
    sent, _ = limit_step(current, goal, max_step, max_angle)
    assert current.distance_to(sent) <= max_step + 1e-12
    assert current.angle_to(sent) <= max_angle + 1e-6


@given(xyz, xyz, cap)
def test_direction_is_preserved(
    p0: tuple[float, float, float], p1: tuple[float, float, float], max_step: float
) -> None:
    current, goal = Pose.from_translation(p0), Pose.from_translation(p1)
    sent, clamped = limit_step(current, goal, max_step)
    want = goal.position - current.position
    got = sent.position - current.position
    if clamped and np.linalg.norm(got) > 1e-9:
        assert np.dot(want, got) > 0
        np.testing.assert_allclose(np.cross(want, got), 0.0, atol=1e-12)


@given(xyz, st.tuples(*(st.floats(-1e-3, 1e-3, allow_nan=False),) * 3))
def test_a_goal_within_the_cap_is_reached_exactly(
    p0: tuple[float, float, float], delta: tuple[float, float, float]
) -> None:
    current = Pose.from_translation(p0)
    goal = Pose.from_translation(np.add(p0, delta))
    sent, clamped = limit_step(current, goal, max_step=2e-3)
    assert not clamped
    assert sent is goal


def test_a_far_goal_is_clamped_to_exactly_the_cap() -> None:
    sent, clamped = limit_step(Pose.identity(), Pose.from_translation([0.0, 0.0, 0.01]), 0.001)
    assert clamped
    np.testing.assert_allclose(sent.position, [0.0, 0.0, 0.001])


@given(xyz)
def test_envelope_contains_exactly_the_box(point: tuple[float, float, float]) -> None:
    lo, hi = (-0.06, -0.06, 0.04), (0.06, 0.06, 0.16)
    inside = all(a <= p <= b for a, p, b in zip(lo, point, hi, strict=True))
    assert in_envelope(point, lo, hi) is inside


def test_envelope_refuses_non_finite_points() -> None:
    assert not in_envelope([math.nan, 0.0, 0.1], (-1, -1, -1), (1, 1, 1))
    assert not in_envelope([math.inf, 0.0, 0.1], (-1, -1, -1), (1, 1, 1))
