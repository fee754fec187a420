"""Instruments over the gallbladder: occluders, neither boundary nor free edge (issue: twin)."""

from __future__ import annotations

import numpy as np
from perception_synthetic import HEIGHT, WIDTH, SyntheticScene, coverage, make_scene, mean_error

from perception.boundary import BoundaryQuality, extract_boundary


def _shaft(scene: SyntheticScene, u0: float, u1: float, lift: float = 0.02) -> tuple[
        SyntheticScene, np.ndarray]:
    """A vertical instrument band at u0 <= u < u1, ``lift`` in front of the tissue."""
    u = np.arange(WIDTH)[None, :].repeat(HEIGHT, axis=0)
    band = (u >= u0) & (u < u1)
    cloud = scene.cloud.copy()
    cloud[band] *= (cloud[band][:, 2:3] - lift) / cloud[band][:, 2:3]
    occluded = SyntheticScene(
        gallbladder=scene.gallbladder & ~band,
        liver=scene.liver & ~band,
        liver_bed=scene.liver_bed & ~band,
        cloud=cloud,
        interface=scene.interface,
        attached_interface=scene.attached_interface,
        attach_dir=scene.attach_dir,
        centre_px=scene.centre_px,
        parameters=scene.parameters,
    )
    return occluded, band


def _scene() -> SyntheticScene:
    # Major axis along u, liver below (v larger): the interface runs along u.
    return make_scene(centre=(320.0, 230.0), semi_axes=(140.0, 55.0), angle_deg=0.0, attach=1)


def test_a_shaft_across_the_organ_does_not_pick_the_wrong_half() -> None:
    scene = _scene()
    occluded, band = _shaft(scene, 250.0, 266.0)  # 40 % / 60 % pieces
    without = extract_boundary(occluded.gallbladder, occluded.liver, None, occluded.cloud)
    assert without.ok
    # Largest piece only: well under the coverage bar (this is the bug).
    assert coverage(without.boundary_points, scene.interface) < 0.75

    result = extract_boundary(occluded.gallbladder, occluded.liver, None, occluded.cloud,
                              instruments=band)
    assert result.ok, result.error
    assert coverage(result.boundary_points, scene.interface) >= 0.9
    assert mean_error(result.boundary_points, scene.interface) <= 0.001
    # Nothing measured on the instrument itself.
    pixels = result.boundary_pixels
    assert not band[pixels[:, 1], pixels[:, 0]].any()
    assert result.occluded_points > 0


def test_occluded_contour_is_neither_contact_nor_a_gap_and_is_noted() -> None:
    scene = _scene()
    occluded, band = _shaft(scene, 300.0, 330.0)  # over the middle of the interface
    result = extract_boundary(occluded.gallbladder, occluded.liver, None, occluded.cloud,
                              instruments=band)
    assert result.ok
    assert result.quality is BoundaryQuality.DEGRADED
    assert any("occluded by instruments" in note for note in result.notes)
    # The hidden stretch is not the largest gap: the order still runs end to end, so the
    # boundary starts and ends at the interface's ends, not at the shaft.
    first, last = result.boundary_pixels[0], result.boundary_pixels[-1]
    assert min(first[0], last[0]) < 200
    assert max(first[0], last[0]) > 440


def test_a_shaft_notch_is_not_liver_contact() -> None:
    """A thin shaft crossing the free edge: rays would cross it and find liver beyond."""
    scene = make_scene(centre=(320.0, 230.0), semi_axes=(140.0, 55.0), angle_deg=0.0,
                       attach=1, free_side="lifted_liver", lift=0.004)
    v = np.arange(HEIGHT)[:, None].repeat(WIDTH, axis=1)
    u = np.arange(WIDTH)[None, :].repeat(HEIGHT, axis=0)
    band = (u >= 300) & (u < 306) & (v < 200)  # notch into the free (upper) edge
    cloud = scene.cloud.copy()
    cloud[band] *= (cloud[band][:, 2:3] - 0.02) / cloud[band][:, 2:3]
    gb, liver = scene.gallbladder & ~band, scene.liver & ~band
    result = extract_boundary(gb, liver, None, cloud, instruments=band)
    assert result.ok
    px = result.boundary_pixels
    # No boundary point on the upper (free) half near the notch.
    assert not ((px[:, 1] < 230) & (abs(px[:, 0] - 303) < 20)).any()
    assert mean_error(result.boundary_points, scene.interface) <= 0.001


def test_no_instrument_mask_is_the_old_behaviour() -> None:
    scene = _scene()
    a = extract_boundary(scene.gallbladder, scene.liver, None, scene.cloud)
    b = extract_boundary(scene.gallbladder, scene.liver, None, scene.cloud,
                         instruments=np.zeros_like(scene.gallbladder))
    assert np.array_equal(a.boundary_points, b.boundary_points)
    assert b.occluded_points == 0


def test_a_shaft_along_the_skeleton_leaves_the_boundary_without_a_frame() -> None:
    """Twin seed 92: the forceps' shaft lay along the sac, its skeleton ran under it, and the
    extractor reported no boundary at all ("no valid 3D point on the gallbladder skeleton")
    for 36 Scenes in a row, though the attached edge was in plain view."""
    scene = _scene()
    v = np.arange(HEIGHT)[:, None].repeat(WIDTH, axis=1)
    band = (v >= 205) & (v < 255)  # along the major axis, over the skeleton, end to end
    cloud = scene.cloud.copy()
    cloud[band] *= (cloud[band][:, 2:3] - 0.02) / cloud[band][:, 2:3]
    gb, liver = scene.gallbladder & ~band, scene.liver & ~band
    result = extract_boundary(gb, liver, None, cloud, instruments=band)
    assert result.ok, result.error
    assert coverage(result.boundary_points, scene.interface) >= 0.8
    assert mean_error(result.boundary_points, scene.interface) <= 0.001
    # what needs the skeleton in 3D is not made up
    assert result.skeleton_points.shape == (0, 3)
    assert result.surface_frame is None
    assert result.grasp_point is None
    assert result.quality is BoundaryQuality.DEGRADED
    assert any("skeleton lies under instruments" in note for note in result.notes)


def test_a_skeleton_on_nan_cloud_is_still_no_boundary() -> None:
    """Only instruments excuse the skeleton: where the cloud itself is NaN, nothing is lifted."""
    scene = _scene()
    cloud = scene.cloud.copy()
    cloud[scene.gallbladder] = np.nan
    result = extract_boundary(scene.gallbladder, scene.liver, None, cloud,
                              instruments=np.zeros_like(scene.gallbladder))
    assert not result.ok
    assert result.error is not None
    assert "no valid 3D point on the gallbladder skeleton" in result.error
