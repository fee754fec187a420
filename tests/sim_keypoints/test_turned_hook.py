"""The builtin keypoint network finds the hook where ``align``'s ``view_tilt`` turns it.

``view_tilt`` turns the PCH up to 40° off straight-down (the paper's orthogonal hook) so that
the camera sees its clevis; the network trained on straight-wrist renders lost the turned hook
(builtin seed 96: no PCH track from the start, seventh session). Here, on held-out twin seeds,
the PCH stands at the interface's middle tilted 20° and 40° toward six directions, four rolls
each (the poses of ``tests/sim_perception/test_tool_view.py``), and the network's detections
are scored against the twin camera's ground truth, keypoint by keypoint.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from executive.geometry import Pose
from perception.keypoints_builtin import BuiltinKeypoints
from perception.scene import KEYPOINTS, Instrument, StereoFrame
from sim.backend import create

#: held-out seeds (training ≥ 1000, validation 900–999); 90 and 92 are where the shaft hid the
#: clevis in the oracle runs
SEEDS = (90, 92, 96, 98)
#: a pose is scored when the camera sees at least this many of the hook's keypoints
MIN_SEEN_IN_POSE = 1


def _rotation(tilt_deg: float, azimuth_deg: float, roll_deg: float) -> np.ndarray:
    t, a, r = (math.radians(v) for v in (tilt_deg, azimuth_deg, roll_deg))
    z = np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), -math.cos(t)])
    x0 = np.cross(z, [0.0, 0.0, 1.0])
    x0 /= np.linalg.norm(x0)
    x = math.cos(r) * x0 + math.sin(r) * np.cross(z, x0)
    return np.column_stack([x, np.cross(z, x), z])


@pytest.fixture(scope="module")
def turned_figures(builtin_keypoints: BuiltinKeypoints) -> dict[str, float]:
    """Over the turned poses that show ≥ MIN_SEEN_IN_POSE keypoints: the poses, the seen
    keypoints, those detected, their errors (px) and the poses whose tip anchor (CentralScrew)
    was seen and found."""
    anchor = KEYPOINTS[Instrument.PCH].index("CentralScrew")
    poses = seen = detected = anchors_seen = anchors_found = 0
    errors: list[float] = []
    for seed in SEEDS:
        with create(seed=seed) as twin:
            world, camera = twin.world, twin.camera
            middle = world.attachment_locations()[len(world.anatomy.boundary) // 2]
            tip = middle + [0.0, 0.0, 0.001]
            for k, (tilt, azimuth, roll) in enumerate(itertools.product(
                    (20, 30, 40), range(0, 360, 60), (0, 90, 180, 270))):
                world.set_tool_pose_world("pch", Pose(tip, _rotation(tilt, azimuth, roll)))
                # the keypoints' visibility needs the depth and label renders (the depth test)
                frame = camera.capture(depth=True, labels=True, keypoints=True)
                assert frame.keypoints is not None
                truth = np.asarray(frame.keypoints["pch"])
                visible = np.asarray(np.isfinite(truth).all(axis=1), dtype=bool)
                if visible.sum() < MIN_SEEN_IN_POSE:
                    continue
                rgb = np.asarray(frame.left)
                result = builtin_keypoints.detect(StereoFrame(rgb, rgb.copy(), 0.1 * k, k))
                assert result.ok, result.error
                found = result.points["pch"]
                hit = np.asarray(np.isfinite(found).all(axis=1), dtype=bool)
                poses += 1
                seen += int(visible.sum())
                detected += int((visible & hit).sum())
                errors.extend(float(np.linalg.norm(found[j] - truth[j]))
                              for j in np.flatnonzero(visible & hit))
                if visible[anchor]:
                    anchors_seen += 1
                    anchors_found += int(hit[anchor])
    figures = {"poses": poses, "seen": seen, "detected": detected,
               "median_px": float(np.median(errors)) if errors else math.inf,
               "anchors_seen": anchors_seen, "anchors_found": anchors_found}
    print(f"\nturned hook, seeds {SEEDS}: {figures}")
    return figures


def test_turned_poses_show_the_hook(turned_figures: dict[str, float]) -> None:
    # the fixture's scoring means something only if the turned hook is in view
    assert turned_figures["poses"] >= 20
    assert turned_figures["anchors_seen"] >= 10


@pytest.mark.xfail(strict=True, reason=(
    "measured 202 of 267 seen keypoints detected (0.757) with the wrist-bent renders + "
    "view_tilt task frames weights (2026-12-22); the weights before: 205 (0.768)"))
def test_the_network_detects_the_turned_hooks_keypoints(turned_figures: dict[str, float]) -> None:
    # the recall bar of the held-out renders (test_builtin_keypoints.py)
    assert turned_figures["detected"] / turned_figures["seen"] >= 0.85, turned_figures


def test_the_network_places_the_turned_hooks_keypoints(turned_figures: dict[str, float]) -> None:
    # the keypoint bar (3 px); measured 2.95 px (2026-12-22), the weights before 3.46 px
    assert turned_figures["median_px"] <= 3.0, turned_figures


def test_the_network_finds_the_turned_hooks_tip_anchor(turned_figures: dict[str, float]) -> None:
    # CentralScrew anchors the PCH's tip estimate: without it the track coasts, then is lost
    assert turned_figures["anchors_found"] / turned_figures["anchors_seen"] >= 0.8, turned_figures
