"""``align`` with ``view_tilt``: the hook turned to where the camera sees its keypoints.

The rig's psm1 has its remote centre 50 mm beside the camera, at the camera's depth, so its
shaft reaches the boundary about 20 deg off the line of sight, as the twin's does (12-27 deg on
seeds 85-95): standing orthogonal to the surface the shaft covers the clevis and its screws.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from executive.geometry import Pose
from executive.supervisor import RunState
from executive.testing import Rig
from executive.visual import DEFAULT_KEYPOINT_OFFSETS
from skills.align import AlignParams, lean_away_from_camera
from skills.frames import DISSECT_MAPPING, rotation_angle
from skills.tool_view import keypoints_in_view
from tests.skills.kit import LiveScenes, end_of, one_skill_tree, rig_with, run
from tests.skills.test_dissection_skills import PROJECTION, SHAPE, Tissue

PCH = DEFAULT_KEYPOINT_OFFSETS["pch"]
RCM = np.array([0.05, 0.0, 0.0])  # psm1's base origin in the camera frame (RIG_REGISTRATIONS)
VIEW = {"arm": "psm1", "role": "dissect", "max_rate": "30 deg/s", "lean": "35 deg",
        "view_tilt": "40 deg"}


def aligning(params: dict[str, object], *, offsets: bool = True) -> Rig:
    rig = rig_with(one_skill_tree("align", params), LiveScenes(Tissue()))
    if offsets:  # as a run's config gives them (executive/session.py)
        rig.runtime.visual["psm1"].keypoint_offsets = {
            name: np.asarray(offset) for name, offset in PCH.items()}
    return rig


def views_along_boundary(rig: Rig, rotation: np.ndarray) -> int:
    """Keypoint views the model gives at five points of the rig's boundary."""
    rig.runtime.refresh_scene()
    scene = rig.runtime.scene
    assert scene is not None
    points = scene.boundary_points[np.linspace(0, scene.boundary_points.shape[0] - 1, 5)
                                   .round().astype(int)]
    return sum(sum(keypoints_in_view(PROJECTION, SHAPE, Pose(p, rotation), PCH, RCM,
                                     shaft_start=0.0095, shaft_radius=0.0042).values())
               for p in points)


def mapped(rig: Rig) -> np.ndarray:
    scene = rig.runtime.scene
    assert scene is not None
    assert scene.surface_frame is not None
    return DISSECT_MAPPING.tool_rotation(scene.surface_frame)


def test_the_rig_hook_orthogonal_to_the_surface_shows_few_keypoints() -> None:
    rig = aligning(VIEW)
    rig.runtime.refresh_scene()
    assert views_along_boundary(rig, mapped(rig)) <= 10  # of 40: the shaft covers the clevis


def test_view_tilt_turns_the_hook_to_where_the_camera_sees_more_of_it() -> None:
    rig = run(aligning(VIEW))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    final = rig.drivers["psm1"].measured_cp_camera().value.rotation
    orthogonal = mapped(rig)
    assert views_along_boundary(rig, final) >= views_along_boundary(rig, orthogonal) + 10
    scene = rig.runtime.scene
    assert scene is not None
    assert scene.surface_frame is not None
    leaned = lean_away_from_camera(orthogonal, scene.surface_frame.origin, math.radians(35.0))
    assert views_along_boundary(rig, final) > views_along_boundary(rig, leaned)
    turned = rotation_angle(orthogonal, final)
    assert math.radians(5.0) < turned <= math.radians(40.0 * math.sqrt(2.0)) + 0.05
    # the hook stays within the tilt of orthogonal to the surface
    assert math.degrees(math.acos(float(final[:, 2] @ orthogonal[:, 2]))) <= 40.0 + 2.0
    detail = end_of(rig)["detail"]
    assert "view: turned" in detail
    assert "keypoint views along the boundary" in detail


def test_without_keypoints_to_model_the_lean_applies_and_the_detail_says_so() -> None:
    rig = run(aligning(VIEW, offsets=False))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    scene = rig.runtime.scene
    assert scene is not None
    assert scene.surface_frame is not None
    leaned = lean_away_from_camera(mapped(rig), scene.surface_frame.origin, math.radians(35.0))
    final = rig.drivers["psm1"].measured_cp_camera().value.rotation
    assert rotation_angle(final, leaned) <= math.radians(2.0)
    assert "view not chosen (the arm's correction knows no keypoints): leaned 35°" in (
        end_of(rig)["detail"])


def test_view_tilt_is_bounded() -> None:
    assert AlignParams(arm="psm1", role="dissect").view_tilt == 0.0
    with pytest.raises(ValueError, match="view_tilt"):
        AlignParams.model_validate({"arm": "psm1", "role": "dissect", "view_tilt": "70 deg"})
