"""Stereo endoscope: classes, depth/label agreement, the camera convention, calibration."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.calibration import load_calibration
from perception.scene import KEYPOINTS, LABELS, Instrument, StereoCamera
from sim.backend import SimBackend


def test_camera_implements_the_protocol(scene: SimBackend) -> None:
    assert isinstance(scene.camera, StereoCamera)
    cal = scene.camera.calibration
    assert cal.image_size == (640, 512)
    assert cal.baseline == 0.005
    assert not np.asarray(cal.D_left).any()


def test_default_scene_contains_every_class(scene: SimBackend) -> None:
    frame = scene.camera.capture()
    assert frame.labels is not None
    assert frame.depth is not None
    present = set(np.unique(frame.labels).tolist())
    assert present == set(LABELS.values())
    assert frame.left.shape == (512, 640, 3)
    assert frame.right.shape == (512, 640, 3)
    assert not np.array_equal(frame.left, frame.right)  # two viewpoints


def test_working_distance_is_endoscope_like(scene: SimBackend) -> None:
    frame = scene.camera.capture(labels=False, keypoints=False)
    assert frame.depth is not None
    centre = frame.depth[256, 320]
    assert 0.06 <= centre <= 0.13


def test_labels_agree_with_depth(scene: SimBackend) -> None:
    frame = scene.camera.capture()
    labels, depth = np.asarray(frame.labels), np.asarray(frame.depth)
    # Background exactly where nothing was hit.
    assert np.mean((labels == 0) == np.isnan(depth)) > 0.999
    # Large depth jumps between neighbours happen at label edges (instrument over tissue).
    dz = np.abs(np.diff(depth, axis=1))
    edge = labels[:, 1:] != labels[:, :-1]
    jumps = np.nan_to_num(dz, nan=0.0) > 0.004
    assert jumps.sum() > 20
    assert edge[jumps].mean() > 0.95
    # And instrument/tissue label edges are depth discontinuities.
    inst = np.isin(labels, [LABELS["fbf"], LABELS["pch"]])
    tissue = np.isin(labels, [LABELS["liver"], LABELS["gallbladder"], LABELS["liver_bed"]])
    boundary = (inst[:, 1:] & tissue[:, :-1]) | (tissue[:, 1:] & inst[:, :-1])
    assert np.nanmedian(dz[boundary]) > 0.004


def test_depth_unprojects_onto_the_liver(scene: SimBackend) -> None:
    """Camera convention: a liver pixel's depth, unprojected with K, lies on the liver."""
    frame = scene.camera.capture(keypoints=False)
    labels, depth = np.asarray(frame.labels), np.asarray(frame.depth)
    K = np.asarray(scene.camera.calibration.K_left)
    v, u = np.nonzero(labels == LABELS["liver"])
    pick = np.linspace(0, len(u) - 1, 400).astype(int)
    u, v = u[pick], v[pick]
    z = depth[v, u]
    cam = np.column_stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])
    world = scene.camera.pose_world.apply(cam)
    distance = [scene.world.anatomy.liver_distance(p) for p in world]
    assert np.median(np.abs(distance)) < 0.0003
    # The liver mesh is a faceted patch of the sphere: allow its chord error.
    assert np.max(np.abs(distance)) < 0.0015


def test_known_point_projects_where_label_and_keypoint_say(scene: SimBackend) -> None:
    frame = scene.camera.capture()
    labels = np.asarray(frame.labels)
    assert frame.keypoints is not None
    centre_3d = scene.ground_truth.keypoints_3d()["fbf"][KEYPOINTS[Instrument.FBF].index("Center")]
    uv = scene.camera.project(centre_3d)[0]
    assert np.isfinite(uv).all()
    # The FBF pivot pin is at the jaw root; its projection must be labelled FBF nearby.
    head = scene.ground_truth.keypoints_3d()["fbf"][0]
    hu, hv = np.round(scene.camera.project(head)[0]).astype(int)
    assert labels[hv - 2 : hv + 3, hu - 2 : hu + 3].max() == LABELS["fbf"]
    # Visible keypoints in the frame equal the ground-truth projections.
    kp = np.asarray(frame.keypoints["fbf"])
    visible = np.isfinite(kp).all(axis=1)
    assert visible.any()
    truth = scene.ground_truth.keypoints_2d()["fbf"]
    np.testing.assert_allclose(kp[visible], truth[visible])
    # And the tool origin from the instrument pose agrees with the Center keypoint.
    pose = scene.ground_truth.instrument_pose("fbf")
    np.testing.assert_allclose(pose.position, centre_3d, atol=1e-9)
    assert kp.shape == (5, 2)
    assert np.asarray(frame.keypoints["pch"]).shape == (8, 2)


def test_optional_outputs_are_skipped(scene: SimBackend) -> None:
    frame = scene.camera.capture(depth=False, labels=False, keypoints=False)
    assert frame.depth is None
    assert frame.labels is None
    assert frame.keypoints is None


def test_calibration_round_trips(scene: SimBackend, tmp_path: Path) -> None:
    path = tmp_path / "camera.yaml"
    scene.camera.save_calibration(path)
    loaded = load_calibration(path)
    np.testing.assert_allclose(loaded.K_left, scene.camera.calibration.K_left)
    np.testing.assert_allclose(loaded.T, [-0.005, 0.0, 0.0])


def test_stereo_disparity_matches_baseline(scene: SimBackend) -> None:
    """A point seen by both eyes shifts by f·b/z pixels, as the calibration says."""
    cal = scene.camera.calibration
    p = scene.ground_truth.keypoints_3d()["fbf"][2]
    right = p + np.asarray(cal.T)
    f = np.asarray(cal.K_left)[0, 0]
    u_left = scene.camera.project(p)[0, 0]
    u_right = scene.camera.project(right)[0, 0]
    assert u_left - u_right == np.float64(f * cal.baseline / p[2]).round(9) or np.isclose(
        u_left - u_right, f * cal.baseline / p[2]
    )


def test_a_keypoint_under_a_surface_other_than_its_own_tool_is_not_reported(
        scene: SimBackend) -> None:
    """Twin oracle seed 85: the hook's CentralHook, 1.1 mm under the tissue it was cutting,
    was reported, lifted onto the shaft beside it 31 mm off, and the vision/kinematics monitor
    stopped the run. A site lies inside its own tool's geometry (up to 3 mm behind the surface
    its pixel shows); behind anything else by more than 0.5 mm it is covered."""
    camera = scene.camera
    site = camera.keypoints_3d()["pch"][KEYPOINTS[Instrument.PCH].index("CentralHook")]
    u, v = np.round(camera.project(site[None])[0]).astype(int)
    k = KEYPOINTS[Instrument.PCH].index("CentralHook")

    def reported(surface_in_front: float, label: str | None) -> bool:
        depth = np.full((camera.height, camera.width), np.nan)
        depth[v, u] = site[2] - surface_in_front
        labels = None
        if label is not None:
            labels = np.full((camera.height, camera.width), LABELS[label], dtype=np.uint8)
        return bool(np.isfinite(camera._keypoints(depth, labels)["pch"][k]).all())

    assert not reported(0.001, "gallbladder")  # sunk 1 mm into the tissue
    assert reported(0.001, "pch")  # its own hook's surface, 1 mm in front of the site
    assert not reported(0.004, "pch")  # beyond the own-tool tolerance
    assert reported(0.0003, "gallbladder")  # touching it, within the cover tolerance
    assert reported(0.001, None)  # without labels: the own-tool tolerance, as before


def test_the_endoscope_frames_the_whole_gallbladder_at_rest() -> None:
    """Every seed's view shows the sac whole, a margin from the image's edges, within the
    working distance: a view that crops the sac leaves attachments nobody can see (seeds 103
    and 2005 ended "what lies beyond may still be attached")."""
    import math

    from sim.anatomy import generate
    from sim.backend import DEFAULT_CONFIG
    from sim.config import load_config

    config = load_config(DEFAULT_CONFIG)
    cam = config.camera
    f = (cam.height / 2.0) / math.tan(cam.fovy / 2.0)
    margin_u = 0.5 * cam.frame_margin * cam.width
    margin_v = 0.5 * cam.frame_margin * cam.height
    for seed in (*range(0, 120, 3), 103, 2005):
        anatomy = generate(config, seed)
        local = (anatomy.points - anatomy.camera_position) @ anatomy.camera_rotation
        u = cam.width / 2.0 + f * local[:, 0] / local[:, 2]
        v = cam.height / 2.0 + f * local[:, 1] / local[:, 2]
        assert u.min() >= margin_u - 1e-6, seed
        assert u.max() <= cam.width - margin_u + 1e-6, seed
        assert v.min() >= margin_v - 1e-6, seed
        assert v.max() <= cam.height - margin_v + 1e-6, seed
        distance = float(np.median(local[:, 2]))
        assert 0.07 <= distance <= cam.working_distance.high + 0.01, (seed, distance)
