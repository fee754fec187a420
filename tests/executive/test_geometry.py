"""SE(3) poses: composition, inversion and frames, as property tests."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from executive.geometry import Pose, rotation_between

finite = st.floats(-0.5, 0.5, allow_nan=False)
vec = st.tuples(finite, finite, finite)
angle = st.floats(-np.pi, np.pi, allow_nan=False)


@st.composite
def poses(draw: st.DrawFn) -> Pose:
    axis = np.array(draw(vec)) + np.array([1e-3, 0, 0])
    axis /= np.linalg.norm(axis)
    return Pose.from_rotvec(draw(vec), axis * draw(angle))


@given(poses(), poses(), vec)
def test_composition_applies_right_to_left(a: Pose, b: Pose, point: tuple[float, ...]) -> None:
    p = np.array(point)
    np.testing.assert_allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-12)


@given(poses())
def test_a_pose_composed_with_its_inverse_is_the_identity(a: Pose) -> None:
    assert (a @ a.inverse()).isclose(Pose.identity(), atol=1e-9)


@given(poses())
def test_quaternion_round_trip(a: Pose) -> None:
    assert Pose.from_quaternion(a.position, a.quaternion()).isclose(a, atol=1e-9)


@given(vec, vec)
def test_rotation_between_maps_a_onto_b(a: tuple[float, ...], b: tuple[float, ...]) -> None:
    u, v = np.array(a) + [1e-3, 0, 0], np.array(b) + [0, 1e-3, 0]
    r = rotation_between(u, v)
    np.testing.assert_allclose(r @ (u / np.linalg.norm(u)), v / np.linalg.norm(v), atol=1e-9)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)


def test_an_improper_rotation_is_refused() -> None:
    with pytest.raises(ValueError, match="not a proper rotation"):
        Pose(np.zeros(3), np.diag([1.0, 1.0, -1.0]))


def test_poses_are_immutable() -> None:
    pose = Pose.identity()
    with pytest.raises(ValueError, match="read-only"):
        pose.position[0] = 1.0
