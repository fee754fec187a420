"""Surface-to-tool axis mappings: the paper's defaults and what a mapping may not be."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from executive.testing import make_scene
from skills.frames import (
    DISSECT_MAPPING,
    GRASP_MAPPING,
    AxisMapping,
    nearest_rotation,
    rotate_towards,
    rotation_angle,
    surface_axis,
    tool_axis,
)


def test_grasp_mapping_approaches_through_the_surface_and_pulls_away_from_the_boundary() -> None:
    frame = make_scene(0.0).surface_frame
    assert frame is not None
    r = GRASP_MAPPING.tool_rotation(frame)
    assert np.allclose(tool_axis(r, "-x"), -frame.normal)  # approach: into the surface
    assert np.allclose(tool_axis(r, "-z"), -frame.secondary)  # pull: away from the boundary
    assert abs(float(tool_axis(r, "-z") @ frame.normal)) < 1e-9  # tangential to the surface


def test_dissect_mapping_stands_the_hook_orthogonal_to_the_surface() -> None:
    frame = make_scene(0.0).surface_frame
    assert frame is not None
    r = DISSECT_MAPPING.tool_rotation(frame)
    assert np.allclose(tool_axis(r, "+z"), -frame.normal)  # shaft distal into the surface
    assert np.allclose(tool_axis(r, "-z"), surface_axis(frame, "+normal"))  # retract: up


def test_mappings_must_be_proper_rotations() -> None:
    with pytest.raises(ValidationError, match="left-handed"):
        AxisMapping(x="+normal", y="+primary", z="-secondary")
    with pytest.raises(ValidationError, match="three different"):
        AxisMapping(x="+normal", y="-normal", z="+secondary")


def test_rotate_towards_caps_the_angle_and_reaches_the_goal() -> None:
    goal = nearest_rotation(np.array([[0.0, -1, 0], [0, 0, 1], [-1, 0, 0]]))
    step = rotate_towards(np.eye(3), goal, math.radians(5.0))
    assert rotation_angle(np.eye(3), step) == pytest.approx(math.radians(5.0))
    assert rotation_angle(step, goal) == pytest.approx(rotation_angle(np.eye(3), goal)
                                                       - math.radians(5.0))
    assert np.allclose(rotate_towards(goal, goal, 0.0), goal)


def test_nearest_rotation_repairs_a_slightly_skewed_pca_frame() -> None:
    skewed = np.eye(3) + 1e-3 * np.array([[0, 1, 0], [0, 0, 0], [0, 0, 0]])
    r = nearest_rotation(skewed)
    assert np.allclose(r @ r.T, np.eye(3))
    assert np.linalg.det(r) == pytest.approx(1.0)
