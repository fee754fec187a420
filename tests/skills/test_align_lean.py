"""``lean`` tilts the aligned shaft away from the camera's line of sight by exactly that much."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skills.align import AlignParams, lean_away_from_camera


def angle(a: np.ndarray, b: np.ndarray) -> float:
    return math.acos(float(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


@pytest.mark.parametrize("tilt_deg", [0.0, 10.0, 27.0, 45.0])
@pytest.mark.parametrize("lean_deg", [10.0, 35.0])
def test_the_shaft_leans_further_from_the_line_of_sight(tilt_deg: float, lean_deg: float) -> None:
    point = np.array([0.01, -0.02, 0.09])
    sight = point / np.linalg.norm(point)
    # A shaft (tool z) at tilt_deg from the line of sight, in an arbitrary plane.
    z = Rotation.from_rotvec(np.radians(tilt_deg) * np.array([1.0, 0.3, 0.0]) /
                             np.linalg.norm([1.0, 0.3, 0.0])).apply(sight)
    rotation = Rotation.align_vectors([z], [[0.0, 0.0, 1.0]])[0].as_matrix()
    leaned = lean_away_from_camera(rotation, point, math.radians(lean_deg))
    assert np.allclose(leaned.T @ leaned, np.eye(3), atol=1e-9)
    assert np.linalg.det(leaned) == pytest.approx(1.0)
    before = math.degrees(angle(rotation[:, 2], sight))
    assert math.degrees(angle(leaned[:, 2], sight)) == pytest.approx(before + lean_deg,
                                                                     abs=1e-6)
    # Only tilted: the lean turns the frame by the lean angle, no more.
    relative = Rotation.from_matrix(rotation.T @ leaned).magnitude()
    assert math.degrees(relative) == pytest.approx(lean_deg, abs=1e-6)


def test_no_lean_is_the_papers_mapping_and_lean_is_bounded() -> None:
    assert AlignParams(arm="psm1", role="dissect").lean == 0.0
    with pytest.raises(ValueError, match="lean"):
        AlignParams.model_validate({"arm": "psm1", "role": "dissect", "lean": "70 deg"})
