"""Window-median lifting of 2D keypoints with MAD outlier rejection."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from perception_synthetic import K

from perception.lifting import LiftingParams, lift_point, lift_points
from perception.stereo import cloud_from_depth


def _plane(depth: float = 0.1, shape: tuple[int, int] = (64, 80)) -> np.ndarray:
    return cloud_from_depth(np.full(shape, depth), K)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    st.integers(0, 10),  # outliers among the 25 window points: always a minority
    st.floats(0.01, 0.05),  # how far in front (instrument over tissue), metres
    st.integers(0, 2**31 - 1),
)
def test_median_rejects_a_minority_of_outliers(count: int, offset: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    cloud = _plane()
    cloud[..., :] += rng.normal(0.0, 0.0002, cloud.shape)  # stereo noise
    u, v = 40, 30
    window = [(v + dv, u + du) for dv in range(-2, 3) for du in range(-2, 3)]
    for i in rng.choice(len(window), size=count, replace=False):
        r, c = window[i]
        cloud[r, c] *= (0.1 - offset) / 0.1  # the same ray, nearer the camera
    truth = _plane()[v, u]
    lifted = lift_point((u, v), cloud)
    assert np.linalg.norm(lifted - truth) <= 0.0006


def test_outliers_are_rejected_not_averaged() -> None:
    cloud = _plane()
    u, v = 40, 30
    cloud[v - 2 : v + 3, u - 2 : u + 3][:2] = np.array([0.0, 0.0, 0.02])  # 10 of 25 points
    lifted = lift_point((u, v), cloud)
    # The inliers are the window's lower three rows: their median is one pixel (0.17 mm) below.
    np.testing.assert_allclose(lifted, _plane()[v + 1, u], atol=1e-9)
    mean = np.nanmean(cloud[v - 2 : v + 3, u - 2 : u + 3].reshape(-1, 3), axis=0)
    assert np.linalg.norm(mean - _plane()[v, u]) > 0.01  # what a plain mean would have done


def test_nan_aware_and_nan_when_too_few_valid_points() -> None:
    cloud = _plane()
    u, v = 40, 30
    cloud[v - 2 : v + 3, u - 2 : u + 3] = np.nan
    cloud[v, u] = _plane()[v, u]
    cloud[v, u + 1] = _plane()[v, u + 1]
    assert np.isnan(lift_point((u, v), cloud)).all()  # 2 valid < min_valid 3
    params = LiftingParams(min_valid=2)
    assert np.isfinite(lift_point((u, v), cloud, params)).all()
    cloud[v, u + 2] = _plane()[v, u + 2]
    np.testing.assert_allclose(lift_point((u, v), cloud), _plane()[v, u + 1], atol=1e-12)


def test_undetected_outside_or_malformed_give_nan_rows() -> None:
    cloud = _plane()
    points = np.array([[np.nan, 3.0], [-5.0, 3.0], [10.0, 1000.0], [10.2, 9.7]])
    lifted = lift_points(points, cloud)
    assert lifted.shape == (4, 3)
    assert np.isnan(lifted[:3]).all()
    np.testing.assert_allclose(lifted[3], _plane()[10, 10], atol=1e-9)
    assert np.isnan(lift_points(points, np.zeros((5, 5)))).all()


def test_window_at_the_image_border_uses_what_is_inside() -> None:
    cloud = _plane()
    np.testing.assert_allclose(lift_point((0, 0), cloud), np.median(cloud[:3, :3].reshape(-1, 3),
                                                                     axis=0))


def test_window_must_be_odd() -> None:
    with pytest.raises(ValueError, match="odd"):
        LiftingParams(window=4)


def test_with_the_instrument_mask_a_keypoint_between_open_jaws_is_nan() -> None:
    """Tissue 20 mm behind two jaws; the keypoint sits in the gap between them."""
    cloud = _plane(0.11)
    jaw_cloud = _plane(0.09)
    own = np.zeros(cloud.shape[:2], dtype=bool)
    own[20:40, 30:36] = True  # left jaw
    own[20:40, 44:50] = True  # right jaw
    cloud[own] = jaw_cloud[own]
    gap = np.array([40.0, 30.0])
    plain = lift_point(gap, cloud)
    assert plain[2] == pytest.approx(0.11)  # the tissue behind: the old, wrong answer
    assert np.isnan(lift_point(gap, cloud, mask=own)).all()
    # On a jaw, and at a jaw's edge (half the window is tissue), the jaw's depth.
    on_jaw = lift_points(np.array([[33.0, 30.0], [36.0, 30.0]]), cloud, mask=own)
    assert on_jaw[:, 2] == pytest.approx([0.09, 0.09])


def test_own_mask_fraction_and_shape() -> None:
    cloud = _plane(0.1)
    own = np.zeros(cloud.shape[:2], dtype=bool)
    own[30, 40:43] = True  # 3 of 25 window pixels: below the 25 % floor
    assert np.isnan(lift_point((40, 30), cloud, mask=own)).all()
    own[28:31, 40:43] = True  # 9 of 25
    assert np.isfinite(lift_point((40, 30), cloud, mask=own)).all()
    assert np.isnan(lift_point((40, 30), cloud, mask=own[:10])).all()  # wrong shape: NaN


def _two_layers() -> tuple[np.ndarray, int, int]:
    """A keypoint on a screw 100 mm away, 15 of its 25 window pixels the shaft's rim in front."""
    cloud = _plane()
    u, v = 40, 30
    window = cloud[v - 2 : v + 3, u - 2 : u + 3]
    window[:3] *= 0.085 / 0.1  # the rim: the same rays, 15 mm nearer the camera
    return cloud, u, v


def test_without_a_prior_the_window_median_keeps_the_majority_layer() -> None:
    cloud, u, v = _two_layers()
    assert abs(lift_point((u, v), cloud)[2] - 0.085) < 1e-9  # on the rim, 15 mm off


def test_two_layers_of_the_tools_own_pixels_without_a_prior_are_unmeasured() -> None:
    """Twin seed 24: PCH RightScrewTop lifted 12-13 mm nearer the camera, onto the tool's own
    shaft in front of it, as a new track; the vision/kinematics monitor stopped the run. Both
    layers are the tool's pixels: which one the keypoint is on, only a prior can tell."""
    cloud, u, v = _two_layers()
    own = np.ones(cloud.shape[:2], dtype=bool)  # rim and screw: both the instrument's pixels
    assert np.isnan(lift_point((u, v), cloud, mask=own)).all()
    prior = _plane()[v, u]
    assert abs(lift_point((u, v), cloud, mask=own, prior=prior)[2] - 0.1) < 1e-9
    one_layer = _plane()
    assert np.isfinite(lift_point((u, v), one_layer, mask=own)).all()
    # a minority below two_layer_fraction (4 of 25 pixels) is still rejected as outliers
    few = _plane()
    few[v - 2, u - 2 : u + 2] *= 0.085 / 0.1
    assert abs(lift_point((u, v), few, mask=own)[2] - 0.1) < 0.001


def test_a_confirmed_tracks_prior_measures_the_layer_it_is_on() -> None:
    cloud, u, v = _two_layers()
    prior = _plane()[v, u] + np.array([0.0003, 0.0, 0.0012])  # predicted 1.2 mm off in depth
    lifted = lift_point((u, v), cloud, prior=prior)
    assert abs(lifted[2] - 0.1) < 1e-9  # on the screw, not the rim
    # the median of the screw layer's two rows, 1.5 pixels (0.25 mm) below the keypoint's
    np.testing.assert_allclose(lifted, (_plane()[v + 1, u] + _plane()[v + 2, u]) / 2, atol=1e-9)


def test_a_window_that_contradicts_the_prior_with_no_layer_at_it_is_unmeasured() -> None:
    """Twin seed 30, builtin masks: the hook's RightScrewTop window mixed the screw with the
    tissue behind it (the learned mask's edge), the median lay 8 mm deep, and the monitor
    stopped the run. No layer at the confirmed track's depth: unmeasured, the track coasts."""
    cloud, u, v = _two_layers()
    far = _plane()[v, u] * 1.2  # 20 mm behind the screw: nothing there
    assert np.isnan(lift_point((u, v), cloud, prior=far)).all()
    assert np.isfinite(lift_point((u, v), cloud)).all()  # without a prior: the majority


def test_a_prior_at_the_window_medians_layer_changes_nothing() -> None:
    cloud, u, v = _two_layers()
    rim = lift_point((u, v), cloud)
    np.testing.assert_array_equal(lift_point((u, v), cloud, prior=rim + 0.001), rim)


def test_priors_of_another_shape_are_refused() -> None:
    with pytest.raises(ValueError, match=r"priors must be \(2, 3\)"):
        lift_points(np.zeros((2, 2)), _plane(), priors=np.zeros((3, 3)))
