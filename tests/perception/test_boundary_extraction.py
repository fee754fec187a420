"""Properties of the boundary extractor on synthetic scenes with a known attached interface."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from perception_synthetic import (
    FOCAL,
    HEIGHT,
    WIDTH,
    SyntheticScene,
    coverage,
    make_scene,
    mean_error,
    rigid_motion,
    surface_depth,
)
from scipy.spatial.transform import Rotation

from perception.boundary import (
    BoundaryParams,
    BoundaryQuality,
    BoundaryResult,
    extract_boundary,
    extract_boundary_naive,
)

SETTINGS = settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)


@st.composite
def scenes(
    draw: st.DrawFn, shape: str = "ellipse", planar: bool = False, lifted_liver: bool = True
) -> SyntheticScene:
    b = draw(st.floats(35.0, 65.0))
    a = draw(st.floats(max(80.0, 1.4 * b), 140.0))
    return make_scene(
        centre=(draw(st.floats(280.0, 360.0)), draw(st.floats(230.0, 280.0))),
        semi_axes=(a, b),
        angle_deg=draw(st.floats(0.0, 180.0)),
        attach=draw(st.sampled_from((1, -1))),
        shape=shape,  # type: ignore[arg-type]
        depth=draw(st.floats(0.08, 0.12)),
        tilt=(draw(st.floats(-0.3, 0.3)), draw(st.floats(-0.3, 0.3))),
        curvature=0.0 if planar else draw(st.sampled_from((0.0, 2.0, 4.0))),
        bulge=draw(st.floats(0.0, 0.006)),
        free_side=draw(
            st.sampled_from(("background", "lifted_liver") if lifted_liver else ("background",))
        ),
        bed_band_px=draw(st.sampled_from((0, 8))),
    )


def _extract(
    scene: SyntheticScene, cloud: np.ndarray | None = None, **params: object
) -> BoundaryResult:
    return extract_boundary(
        scene.gallbladder,
        scene.liver,
        scene.liver_bed,
        scene.cloud if cloud is None else cloud,
        BoundaryParams(**params),  # type: ignore[arg-type]
    )


def _expected_deviation(interface: np.ndarray) -> float:
    """Mean distance from the PCA line of the true interface, resampled uniformly by arc length."""
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(interface, axis=0), axis=1))))
    s = np.linspace(0.0, arc[-1], 20000)
    points = np.stack([np.interp(s, arc, interface[:, i]) for i in range(3)], axis=1)
    centred = points - points.mean(axis=0)
    direction = np.linalg.eigh(centred.T @ centred)[1][:, 2]
    residual = centred - np.outer(centred @ direction, direction)
    return float(np.linalg.norm(residual, axis=1).mean())


def _assert_no_result(result: BoundaryResult) -> None:
    assert not result.ok
    assert result.error
    assert result.quality is BoundaryQuality.NONE
    assert result.boundary_points.shape == (0, 3)
    assert result.surface_frame is None
    assert result.grasp_point is None
    assert result.deviation_mean is None
    assert result.deviation_max is None


# --------------------------------------------------------------------------------------------
# Accuracy against the known interface
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(scenes())
def test_boundary_covers_the_true_interface_with_sub_millimetre_error(
    scene: SyntheticScene,
) -> None:
    result = _extract(scene)
    assert result.ok, result.error
    assert coverage(result.boundary_points, scene.attached_interface, tolerance=0.003) >= 0.9
    assert mean_error(result.boundary_points, scene.attached_interface) <= 0.001
    assert np.isfinite(result.boundary_points).all()


@pytest.mark.parametrize("shape", ["ellipse", "d"])
def test_full_coverage_of_the_attached_arc_ends(shape: str) -> None:
    """The ends of the attached arc are where a cone around the PCA axis fails."""
    scene = make_scene(shape=shape, semi_axes=(130.0, 50.0), angle_deg=75.0)  # type: ignore[arg-type]
    result = _extract(scene)
    ends = scene.interface[[0, -1]]
    nearest = np.linalg.norm(result.boundary_points[None] - ends[:, None], axis=2).min(axis=1)
    assert (nearest <= 0.001).all()
    assert coverage(result.boundary_points, scene.interface, tolerance=0.001) >= 0.97


@SETTINGS
@given(scenes(shape="d", planar=True, lifted_liver=False))
def test_straight_interface_has_near_zero_deviation(scene: SyntheticScene) -> None:
    # Free side over background: with liver under a lifted free edge, the first millimetre of
    # the free edge at each corner is within 5 mm of liver in 3D and rightly counts as boundary,
    # which bends the ends of an otherwise straight line.
    result = _extract(scene)
    assert result.ok, result.error
    assert result.deviation_mean is not None
    assert result.deviation_max is not None
    assert result.deviation_mean <= 0.0002
    assert result.deviation_max >= result.deviation_mean


@SETTINGS
@given(scenes(planar=True, lifted_liver=False))
def test_curved_interface_has_the_known_deviation(scene: SyntheticScene) -> None:
    # Background on the free side, for the reason given in the straight-interface test.
    result = _extract(scene)
    assert result.ok, result.error
    expected = _expected_deviation(scene.attached_interface)
    assert result.deviation_mean is not None
    assert abs(result.deviation_mean - expected) <= 0.1 * expected + 0.0001


def test_the_edge_beside_liver_bed_at_an_end_of_the_interface_is_not_boundary() -> None:
    """Bed shows where the gallbladder was dissected off: its edge there is free."""
    scene = make_scene(bed_band_px=10)
    result = _extract(scene)
    assert result.ok, result.error
    assert result.bed_trimmed_points > 0
    assert coverage(result.boundary_points, scene.attached_interface, tolerance=0.001) >= 0.95
    assert mean_error(result.boundary_points, scene.attached_interface) <= 0.001
    dissected = scene.interface[~np.isin(scene.interface, scene.attached_interface).all(axis=1)]
    assert coverage(dissected, result.boundary_points, tolerance=0.003) <= 0.2


def test_a_short_minimum_run_keeps_the_last_attachment_beside_liver_bed() -> None:
    """Twin seed 28, one attachment left at the neck: bed on both sides of it, and the edge
    beside liver there 0.5-1 mm long. The default 3 mm run drops it as the free edge around a
    tip; the twin's perception settings use 0.5 mm (sim/executive_backend.py)."""
    scene = make_scene(angle_deg=90.0)  # the interface runs along v, the liver on +u
    rows = np.arange(scene.liver.shape[0])[:, None]
    end_row = scene.centre_px[1] + 0.8 * 120.0  # near the interface's lower end
    attachment = np.abs(rows - end_row) <= 0.5 * FOCAL * 0.001 / 0.1  # 1 mm of rim at 100 mm
    bed = scene.liver & ~attachment
    short = extract_boundary(scene.gallbladder, scene.liver & attachment, bed, scene.cloud,
                             BoundaryParams(min_attached_run=0.0005))
    assert short.ok, short.error
    assert np.all(np.abs(short.boundary_pixels[:, 1] - end_row) <= 8)  # just that stretch
    default = extract_boundary(scene.gallbladder, scene.liver & attachment, bed, scene.cloud)
    assert not default.ok
    assert "no attachment left" in str(default.error)


def test_with_bed_ends_kept_liver_bed_counts_as_liver() -> None:
    scene = make_scene(bed_band_px=10)
    kept = _extract(scene, liver_bed_ends="keep")
    assert kept.ok, kept.error
    assert kept.bed_trimmed_points == 0
    assert coverage(kept.boundary_points, scene.interface) >= 0.9


def test_bed_between_attached_stretches_stays_in_the_boundary() -> None:
    """A stretch cut in the middle: the interface runs on past it, so nothing is trimmed."""
    scene = make_scene(angle_deg=90.0)  # the interface runs along v
    rows = np.arange(scene.liver.shape[0])[:, None]
    middle = scene.liver & (np.abs(rows - scene.centre_px[1]) < 12)
    result = extract_boundary(scene.gallbladder, scene.liver & ~middle, middle, scene.cloud)
    assert result.ok, result.error
    assert result.bed_trimmed_points == 0
    assert coverage(result.boundary_points, scene.interface) >= 0.9


def test_a_gallbladder_beside_nothing_but_liver_bed_has_no_boundary() -> None:
    scene = make_scene(bed_band_px=10)
    only_bed = extract_boundary(scene.gallbladder, np.zeros_like(scene.liver),
                                scene.liver_bed | scene.liver, scene.cloud)
    _assert_no_result(only_bed)
    assert "liver bed" in str(only_bed.error)
    assert only_bed.bed_trimmed_points > 0


def test_occluding_free_edge_is_not_boundary() -> None:
    """Liver around the whole organ, but the free edge is 12 mm above it: only 3D tells."""
    scene = make_scene(free_side="lifted_liver", lift=0.012, semi_axes=(120.0, 60.0))
    result = _extract(scene)
    assert result.ok
    assert mean_error(result.boundary_points, scene.interface) <= 0.001
    # With the 3D test off (an absurd threshold), the free edge would be taken too.
    loose = _extract(scene, adjacency_distance=0.05)
    assert loose.adjacent_points > 1.5 * result.adjacent_points


# --------------------------------------------------------------------------------------------
# Geometry of the outputs
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(
    scenes(),
    st.tuples(*(st.floats(-1.0, 1.0),) * 3).filter(lambda v: np.linalg.norm(v) > 0.1),
    st.floats(0.0, np.deg2rad(20.0)),
    st.tuples(*(st.floats(-0.01, 0.01),) * 3),
)
def test_rigid_motion_moves_boundary_skeleton_frame_and_grasp_with_the_scene(
    scene: SyntheticScene,
    axis: tuple[float, float, float],
    angle: float,
    translation: tuple[float, float, float],
) -> None:
    R = Rotation.from_rotvec(angle * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()
    t = np.asarray(translation)
    before = _extract(scene)
    after = _extract(scene, cloud=rigid_motion(scene.cloud, R, t))
    assert before.ok
    assert after.ok
    moved = before.boundary_points @ R.T + t
    assert after.boundary_points.shape == moved.shape
    np.testing.assert_allclose(after.boundary_points, moved, atol=1e-9)
    np.testing.assert_allclose(after.skeleton_points, before.skeleton_points @ R.T + t, atol=1e-9)
    assert before.surface_frame is not None
    assert after.surface_frame is not None
    np.testing.assert_allclose(after.surface_frame.origin, R @ before.surface_frame.origin + t,
                               atol=1e-9)
    np.testing.assert_allclose(after.surface_frame.axes, R @ before.surface_frame.axes, atol=1e-6)
    assert before.grasp_point is not None
    assert after.grasp_point is not None
    np.testing.assert_allclose(after.grasp_point, R @ before.grasp_point + t, atol=1e-9)
    assert before.deviation_mean == pytest.approx(after.deviation_mean, abs=1e-9)


@SETTINGS
@given(scenes())
def test_surface_frame_is_right_handed_faces_the_camera_and_points_to_the_boundary(
    scene: SyntheticScene,
) -> None:
    # The whole arc beside liver or bed: half an elliptical rim (bed ends trimmed) has a chord
    # oblique to the organ, which is geometry, not an error of the frame.
    result = _extract(scene, liver_bed_ends="keep")
    frame = result.surface_frame
    assert frame is not None
    np.testing.assert_allclose(frame.axes.T @ frame.axes, np.eye(3), atol=1e-9)
    assert np.linalg.det(frame.axes) == pytest.approx(1.0, abs=1e-9)
    assert frame.normal @ (-frame.origin) > 0
    assert frame.normal[2] < 0
    skeleton_centre = result.skeleton_points.mean(axis=0)
    assert frame.secondary @ (result.boundary_points.mean(axis=0) - skeleton_centre) > 0
    # The primary axis runs along the boundary (its chord), not across it.
    chord = result.boundary_points[-1] - result.boundary_points[0]
    assert abs(frame.primary @ chord) / np.linalg.norm(chord) > 0.8


@SETTINGS
@given(scenes())
def test_boundary_is_ordered_clockwise_from_the_centre(scene: SyntheticScene) -> None:
    result = _extract(scene, liver_bed_ends="keep")  # the whole arc: it spans 0.8 π
    uv = result.boundary_pixels.astype(np.float64)
    # Image coordinates have v down, so an increasing atan2(v, u) is clockwise on the screen.
    angle = np.unwrap(np.arctan2(uv[:, 1] - scene.centre_px[1], uv[:, 0] - scene.centre_px[0]))
    assert (np.diff(angle) >= -0.02).all()
    assert angle[-1] - angle[0] > np.pi * 0.8
    # One stretch: no jump larger than the gaps the extractor bridges.
    steps = np.linalg.norm(np.diff(result.boundary_points, axis=0), axis=1)
    assert (steps <= BoundaryParams().merge_gap).all()
    # It starts at one end of the interface and ends at the other (points within the 5 mm
    # adjacency of the end may extend past it; 5 mm from the liver pixel a ray hits, which lies
    # a little beyond the rim's end point: 5.08 mm at 60 deg with liver all round).
    ends = np.linalg.norm(result.boundary_points[[0, -1]][:, None] - scene.interface[[0, -1]],
                          axis=2)
    assert ends.min(axis=1).max() <= 1.1 * BoundaryParams().adjacency_distance


@SETTINGS
@given(scenes(), st.floats(0.2, 0.8), st.floats(0.0, 0.003))
def test_grasp_point_lies_on_the_surface_between_skeleton_centre_and_boundary(
    scene: SyntheticScene, fraction: float, offset: float
) -> None:
    result = _extract(scene, grasp_fraction=fraction, grasp_offset=offset)
    assert result.grasp_point is not None
    assert result.surface_frame is not None
    on_surface = result.grasp_point + offset * result.surface_frame.normal
    cloud = scene.cloud[scene.gallbladder]
    assert np.linalg.norm(cloud - on_surface, axis=1).min() <= 1e-12
    secondary = result.surface_frame.secondary
    skeleton = (result.skeleton_points @ secondary).mean()
    boundary = (result.boundary_points @ secondary).max()
    assert skeleton - 0.001 <= on_surface @ secondary <= boundary


def test_side_is_the_contact_side_and_can_be_forced() -> None:
    scene = make_scene(angle_deg=90.0, attach=1)  # major axis vertical, liver on the left
    result = _extract(scene)
    assert result.side == "left"
    # Liver all around at the same depth: contact on both sides, resolved and noted.
    surrounded = make_scene(angle_deg=90.0, attach=1, free_side="lifted_liver", lift=0.0)
    auto = _extract(surrounded)
    assert auto.ok
    assert auto.quality is BoundaryQuality.DEGRADED
    assert any("both sides" in note for note in auto.notes)
    right = _extract(surrounded, side="right")
    left = _extract(surrounded, side="left")
    assert right.side == "right"
    assert left.side == "left"
    assert (right.boundary_pixels[:, 0] >= scene.centre_px[0] - 2).all()
    assert coverage(left.boundary_points, surrounded.interface) >= 0.9
    assert mean_error(left.boundary_points, surrounded.interface) <= 0.001


@SETTINGS
@given(scenes())
def test_optimised_and_naive_extractors_agree(scene: SyntheticScene) -> None:
    fast = _extract(scene)
    naive = extract_boundary_naive(scene.gallbladder, scene.liver, scene.liver_bed, scene.cloud)
    assert fast.ok
    assert naive.ok
    np.testing.assert_array_equal(fast.boundary_pixels, naive.boundary_pixels)
    assert fast.deviation_mean == naive.deviation_mean
    assert fast.surface_frame is not None
    assert naive.surface_frame is not None
    cosines = np.sum(fast.surface_frame.axes * naive.surface_frame.axes, axis=0)
    assert (cosines > np.cos(np.deg2rad(10.0))).all()


# --------------------------------------------------------------------------------------------
# Explicit no-result, never an exception
# --------------------------------------------------------------------------------------------


def test_empty_gallbladder_mask_is_an_explicit_no_result() -> None:
    scene = make_scene()
    result = extract_boundary(np.zeros_like(scene.gallbladder), scene.liver, None, scene.cloud)
    _assert_no_result(result)
    assert "empty" in (result.error or "")


def test_tiny_gallbladder_mask_is_an_explicit_no_result() -> None:
    scene = make_scene()
    tiny = np.zeros_like(scene.gallbladder)
    tiny[250:256, 300:306] = True
    result = extract_boundary(tiny, scene.liver, None, scene.cloud)
    _assert_no_result(result)
    assert "too small" in (result.error or "")


def test_nan_cloud_is_an_explicit_no_result() -> None:
    scene = make_scene()
    nan_cloud = np.full_like(scene.cloud, np.nan)
    result = extract_boundary(scene.gallbladder, scene.liver, None, nan_cloud)
    _assert_no_result(result)
    assert result.cloud_valid_fraction == 0.0


def test_nan_masks_and_bad_shapes_are_explicit_no_results() -> None:
    scene = make_scene()
    nan_mask = np.full(scene.gallbladder.shape, np.nan)
    _assert_no_result(extract_boundary(nan_mask, scene.liver, None, scene.cloud))
    _assert_no_result(extract_boundary(scene.gallbladder[:-1], scene.liver, None, scene.cloud))
    _assert_no_result(extract_boundary(scene.gallbladder, scene.liver, None, scene.cloud[..., :2]))
    _assert_no_result(extract_boundary(scene.gallbladder, scene.liver, None, np.zeros((4, 4))))
    strings = np.full(scene.gallbladder.shape, "x")
    _assert_no_result(extract_boundary(scene.gallbladder, strings, None, scene.cloud))


def test_no_liver_contact_keeps_the_skeleton_but_reports_no_boundary() -> None:
    scene = make_scene()
    result = extract_boundary(scene.gallbladder, np.zeros_like(scene.liver), None, scene.cloud)
    _assert_no_result(result)
    assert result.skeleton_points.shape[0] > 0
    assert "liver" in (result.error or "")


@SETTINGS
@given(
    scenes(),
    st.lists(
        st.tuples(st.integers(0, WIDTH - 1), st.integers(0, HEIGHT - 1), st.integers(3, 120)),
        max_size=8,
    ),
)
def test_holes_in_the_cloud_never_raise_and_never_give_nan_points(
    scene: SyntheticScene, holes: list[tuple[int, int, int]]
) -> None:
    cloud = scene.cloud.copy()
    for u, v, r in holes:
        cloud[max(0, v - r) : v + r, max(0, u - r) : u + r] = np.nan
    result = _extract(scene, cloud=cloud)
    if result.ok:
        assert np.isfinite(result.boundary_points).all()
        assert np.isfinite(result.skeleton_points).all()
        assert result.boundary_points.shape[0] == result.boundary_pixels.shape[0]
    else:
        _assert_no_result(result)


def test_mask_holes_are_filled_and_stray_blobs_ignored() -> None:
    scene = make_scene()
    clean = _extract(scene)
    noisy = scene.gallbladder.copy()
    noisy[240:260, 300:330] = False  # a specular highlight inside the organ
    noisy[20:40, 600:630] = True  # a stray false positive far away
    result = extract_boundary(noisy, scene.liver, scene.liver_bed, scene.cloud)
    np.testing.assert_array_equal(result.boundary_pixels, clean.boundary_pixels)


def test_fewer_than_the_minimum_points_is_degraded_not_hidden() -> None:
    scene = make_scene()
    liver = np.zeros_like(scene.liver)
    # Liver touching only a few pixels of the attached rim (its right neighbour is gallbladder).
    rim = np.argwhere(scene.liver & np.roll(scene.gallbladder, -1, axis=1))
    v, u = rim[len(rim) // 2]
    liver[v, u - 2 : u + 1] = True
    result = _extract(scene, min_run_points=1, min_boundary_points=5)
    restricted = extract_boundary(
        scene.gallbladder, liver, None, scene.cloud,
        BoundaryParams(min_run_points=1, min_boundary_points=5),
    )
    assert result.quality is BoundaryQuality.OK
    assert restricted.ok
    assert restricted.boundary_count < 5
    assert restricted.quality is BoundaryQuality.DEGRADED
    assert any("boundary points" in note for note in restricted.notes)


def _stepped_interface() -> tuple[SyntheticScene, np.ndarray, np.ndarray, int]:
    """A straight interface (along v, liver towards -u) whose lower half steps 4 mm out onto
    the liver, as twin seed 30's edge did where the pull folded the sac."""
    scene = make_scene(shape="d", angle_deg=90.0, semi_axes=(130.0, 50.0))
    cu, cv = (int(x) for x in np.round(scene.centre_px))
    step_px = round(FOCAL * 0.004 / 0.1)  # 4 mm at the 100 mm working distance
    band = np.zeros_like(scene.gallbladder)
    band[cv:cv + 120, cu - step_px:cu] = True  # flat on the liver: the cloud there is the liver's
    gallbladder, liver = scene.gallbladder | band, scene.liver & ~band
    return scene, gallbladder, liver, step_px


def test_a_step_in_the_attached_edge_is_not_an_end_of_the_interface() -> None:
    scene, gallbladder, liver, step_px = _stepped_interface()
    cu, cv = scene.centre_px
    result = extract_boundary(gallbladder, liver, None, scene.cloud)
    assert result.ok, result.error
    u, v = result.boundary_pixels[:, 0], result.boundary_pixels[:, 1]
    upper, lower = v < cv - 10, v > cv + 10
    assert np.all(np.abs(u[upper] - cu) <= 2), "the upper piece is the original edge"
    assert np.all(np.abs(u[lower] - (cu - step_px)) <= 2), "the lower piece the stepped one"
    assert v.min() < cv - 100, "the upper piece, from its end"
    assert v.max() > cv + 100, "the lower piece, to its end"


def _notched_interface() -> tuple[SyntheticScene, np.ndarray, np.ndarray, int]:
    """A straight interface whose lower half steps 8 mm out onto the liver along a 45° ramp:
    a concave turn, then 11 mm further a convex one, as twin seed 30's edge did under the
    builtin masks where the forceps' pull folded the sac."""
    scene = make_scene(shape="d", angle_deg=90.0, semi_axes=(160.0, 50.0))
    cu, cv = (int(x) for x in np.round(scene.centre_px))
    step_px = round(FOCAL * 0.008 / 0.1)  # 8 mm at the 100 mm working distance
    band = np.zeros_like(scene.gallbladder)
    # From 30 px above the centre to the organ's end: the stepped edge runs 24 mm on to it,
    # longer than the 20 mm span (which is clipped to the run, and would see the end's turn).
    for v in range(cv - 30, cv + 161):
        band[v, cu - min(step_px, v - cv + 30):cu] = True
    gallbladder, liver = scene.gallbladder | band, scene.liver & ~band
    return scene, gallbladder, liver, step_px


def test_a_notch_in_the_attached_edge_is_not_an_end_of_the_interface() -> None:
    """Only a convex turn can end the interface, and a concave one within the span offsets
    it: the notch's two turns leave the interface whole."""
    scene, gallbladder, liver, step_px = _notched_interface()
    cu, cv = scene.centre_px
    result = extract_boundary(gallbladder, liver, None, scene.cloud)
    assert result.ok, result.error
    u, v = result.boundary_pixels[:, 0], result.boundary_pixels[:, 1]
    assert v.min() < cv - 100, "the upper piece, from its end"
    assert v.max() > cv + 100, "the lower piece, to its end"
    lower = v > cv - 30 + step_px + 10
    assert np.all(np.abs(u[lower] - (cu - step_px)) <= 2), "the lower piece is the stepped edge"


def test_over_the_shorter_span_of_before_the_notch_cuts_the_interface_in_two() -> None:
    """The 12 mm span (before 2026-12-22) does not reach back past the 11 mm ramp: the convex
    turn at its foot read 45 degrees, an end."""
    scene, gallbladder, liver, step_px = _notched_interface()
    cv = scene.centre_px[1]
    result = extract_boundary(gallbladder, liver, None, scene.cloud,
                              BoundaryParams(end_corner_span=0.012, end_piece_along_deg=0.0))
    assert result.ok, result.error
    v = result.boundary_pixels[:, 1]
    assert v.min() < cv - 100, "the upper piece and the ramp"
    assert v.max() < cv - 30 + step_px + 10, "not the stepped edge below it"


def test_without_the_span_test_a_step_cuts_the_interface_in_two() -> None:
    """The rule the span test refines: a corner over 3 mm chords alone cuts at the step
    (and the pieces beyond corners are not taken back in)."""
    scene, gallbladder, liver, _ = _stepped_interface()
    cv = scene.centre_px[1]
    result = extract_boundary(gallbladder, liver, None, scene.cloud,
                              BoundaryParams(end_corner_span=0.0, end_piece_along_deg=0.0))
    assert result.ok, result.error
    v = result.boundary_pixels[:, 1]
    assert v.min() > cv - 10 or v.max() < cv + 10, "one piece only"


@pytest.mark.parametrize("span", [0.0, 0.012])
def test_a_piece_beyond_a_corner_that_runs_along_the_organ_stays_boundary(span: float) -> None:
    """Where a corner does cut the interface (no span test, or the short span at the notch),
    the piece beyond it runs along the skeleton's axis, not across the organ's end, and is
    taken back in: the whole interface, both pieces, to its ends (twin seed 110)."""
    for scene, gallbladder, liver, _ in (_stepped_interface(), _notched_interface()):
        cv = scene.centre_px[1]
        result = extract_boundary(gallbladder, liver, None, scene.cloud,
                                  BoundaryParams(end_corner_span=span))
        assert result.ok, result.error
        v = result.boundary_pixels[:, 1]
        assert v.min() < cv - 100, "the upper piece, from its end"
        assert v.max() > cv + 100, "the lower piece, to its end"


def _sac_with_a_rounded_end() -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """A sac flat on the liver (its whole outline within 5 mm of it, as a freed or pulled sac
    lies): attached side straight along v at u = 380, the lower end a square corner, and the
    upper end met at a corner rounded over three bends of 30 degrees about 4 mm apart (builtin
    twin seed 124 under the pull: two bends of 29 degrees, 5 mm apart)."""
    facet = round(FOCAL * 0.004 / 0.1)  # 4 mm at the 100 mm working distance
    right, top, bottom, left = 380, 110, 420, 260
    c30, s30 = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    # Clockwise in the image (v down) from the lower right corner, up the attached side.
    a = (right, top + facet)
    b = (a[0] - facet * s30, a[1] - facet * c30)
    c = (b[0] - facet * c30, b[1] - facet * s30)
    outline = np.array([(right, bottom), a, b, c, (left, c[1]), (left, bottom)], np.float64)
    gallbladder = np.zeros((HEIGHT, WIDTH), np.uint8)
    cv2.fillPoly(gallbladder, [np.round(outline).astype(np.int32)], 1)
    v_grid, u_grid = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    x_n, y_n = (u_grid - WIDTH / 2) / FOCAL, (v_grid - HEIGHT / 2) / FOCAL
    z = surface_depth(x_n, y_n, 0.1, (0.0, 0.0), 0.0)
    cloud = np.stack((x_n * z, y_n * z, z), axis=-1)
    organ = gallbladder.astype(bool)
    return organ, ~organ, cloud, round(c[0]), round(c[1])


def test_an_end_rounded_over_bends_each_under_the_threshold_still_ends_the_interface() -> None:
    """Builtin twin seed 124: the corner where the sac's end met its attached side turned by
    29 degrees twice, under the 35-degree threshold at 3 mm chords; the run went on along the
    free end and the pull read 3 mm of deviation where the boundary had 0.5 mm. Over 6 mm
    chords the rounded corner turns by 60 degrees and ends the interface."""
    gallbladder, liver, cloud, end_u, end_v = _sac_with_a_rounded_end()
    # Both sides lie on the liver; the attached one is given, as the twin's run gives it.
    result = extract_boundary(gallbladder, liver, None, cloud, BoundaryParams(side="right"))
    assert result.ok, result.error
    u, v = result.boundary_pixels[:, 0], result.boundary_pixels[:, 1]
    assert np.all(u >= end_u), "the attached side"
    assert not np.any((v <= end_v + 2) & (u < end_u - 10)), "nothing along the upper end"
    assert result.deviation_mean is not None
    assert result.deviation_mean < 0.0003, "the straight attached side alone"
    without = extract_boundary(gallbladder, liver, None, cloud,
                               BoundaryParams(side="right", end_corner_wide_chord=0.0))
    assert without.ok, without.error
    wu, wv = without.boundary_pixels[:, 0], without.boundary_pixels[:, 1]
    assert np.any((wv <= end_v + 2) & (wu < end_u - 10)), "the 3 mm chords alone go round it"
