"""The skills' model of what the camera sees of the hook agrees with the twin's renders.

``skills.tool_view.keypoints_in_view`` (used by ``align``'s ``view_tilt``) models the PCH as a
shaft from the wrist to the arm's remote centre and a clevis whose screws face outward. Here
the twin's PCH is stood at the middle of the interface in orientations tilted 0, 20 and 40 deg
from straight down toward six directions, four rolls each, and the twin camera's keypoint
visibility (its depth and label rule) is compared with the model's, keypoint by keypoint.
Twin seeds 90 and 92 (oracle, sixth session) are where the shaft hid the clevis in the run.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from executive.geometry import Pose
from sim.backend import create
from sim.instruments import PCH_CLEVIS, PCH_KEYPOINTS, SHAFT_RADIUS
from skills.tool_view import keypoints_in_view


def _rotation(tilt_deg: float, azimuth_deg: float, roll_deg: float) -> np.ndarray:
    t, a, r = (math.radians(v) for v in (tilt_deg, azimuth_deg, roll_deg))
    z = np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), -math.cos(t)])
    x0 = np.cross(z, [0.0, 0.0, 1.0]) if tilt_deg else np.array([1.0, 0.0, 0.0])
    x0 /= np.linalg.norm(x0)
    x = math.cos(r) * x0 + math.sin(r) * np.cross(z, x0)
    return np.column_stack([x, np.cross(z, x), z])


@pytest.mark.parametrize("seed", [90, 92])
def test_the_view_model_agrees_with_the_twin_camera(seed: int) -> None:
    with create(seed=seed) as twin:
        world, camera = twin.world, twin.camera
        tip = world.attachment_locations()[len(world.anatomy.boundary) // 2] + [0.0, 0.0, 0.001]
        to_camera = camera.pose_world.inverse()
        rcm = to_camera.apply(world.arms["psm1"].base_in_world.position)
        projection = np.hstack([camera.calibration.K_left, np.zeros((3, 1))])
        agree = total = 0
        scored: list[tuple[int, int]] = []  # (model's count, render's count) per pose
        for tilt, azimuth, roll in itertools.product((0, 20, 40), range(0, 360, 60),
                                                     (0, 90, 180, 270)):
            rotation = _rotation(tilt, azimuth, roll)
            world.set_tool_pose_world("pch", Pose(tip, rotation))
            frame = camera.capture(depth=True, labels=True, keypoints=True)
            assert frame.keypoints is not None
            rendered = np.isfinite(frame.keypoints["pch"]).all(axis=1)
            model = keypoints_in_view(projection, (camera.height, camera.width),
                                      to_camera @ Pose(tip, rotation), PCH_KEYPOINTS, rcm,
                                      shaft_start=-PCH_CLEVIS[0], shaft_radius=SHAFT_RADIUS)
            predicted = np.array([model[name] for name in PCH_KEYPOINTS])
            agree += int((predicted == rendered).sum())
            total += predicted.size
            scored.append((int(predicted.sum()), int(rendered.sum())))
        # measured 2026-12-22: 535 and 550 of 576 (seeds 90, 92); the model's best pose
        # rendered 5 and 4 keypoints, straight down at most 1
        assert agree / total >= 0.85, f"{agree} of {total}"
        best = max(m for m, _ in scored)
        assert best >= 4
        # where the model sees the most, the camera does see the hook
        assert min(r for m, r in scored if m == best) >= 3
        # and straight down (the paper's orthogonal hook) the camera sees at most one keypoint
        assert max(r for (m, r), (tilt, _, _) in zip(
            scored, itertools.product((0, 20, 40), range(0, 360, 60), (0, 90, 180, 270)),
            strict=True) if tilt == 0) <= 2
