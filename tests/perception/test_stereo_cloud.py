"""Stereo → cloud on synthetic pairs rendered with exactly known geometry."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from perception_synthetic import FOCAL, HEIGHT, WIDTH, K
from scipy.spatial.transform import Rotation

from perception.scene import StereoCalibration, StereoFrame
from perception.stereo import (
    StereoMatcher,
    StereoParams,
    cloud_from_depth,
    disparity_range,
    rectification_maps,
)

BASELINE = 0.005


def _calibration(R: np.ndarray | None = None, T: np.ndarray | None = None) -> StereoCalibration:
    return StereoCalibration(
        image_size=(WIDTH, HEIGHT),
        K_left=K,
        D_left=np.zeros(5),
        K_right=K,
        D_right=np.zeros(5),
        R=np.eye(3) if R is None else R,
        T=np.array([-BASELINE, 0.0, 0.0]) if T is None else T,
    )


def _texture(seed: int) -> np.ndarray:
    """Random texture with energy at several scales (tissue is not white noise)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((HEIGHT, WIDTH), dtype=np.float64)
    for scale, weight in ((16, 0.5), (4, 0.3), (1, 0.2)):
        coarse = rng.random((HEIGHT // scale + 1, WIDTH // scale + 1))
        out += weight * cv2.resize(coarse, (WIDTH, HEIGHT), interpolation=cv2.INTER_CUBIC)
    out = (out - out.min()) / (out.max() - out.min())
    return np.asarray(40.0 + 180.0 * out, dtype=np.float32)


def _rgb(gray: np.ndarray) -> np.ndarray:
    g = np.clip(np.rint(gray), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(np.stack((g, g, g), axis=-1))


def _render_plane(
    texture: np.ndarray, normal: np.ndarray, offset: float, R: np.ndarray, T: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Left = the texture; right = the same plane ``n·X = offset`` (left frame) seen from
    ``X_r = R X_l + T``: each right pixel's ray meets the plane at a point whose left
    projection gives the texture coordinate to sample."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    rays_r = np.stack(((u - K[0, 2]) / FOCAL, (v - K[1, 2]) / FOCAL, np.ones_like(u)), axis=-1)
    rays_l = rays_r @ R  # Rᵀ d for every pixel
    origin_l = -R.T @ T
    s = (offset - normal @ origin_l) / (rays_l @ normal)
    X = s[..., None] * rays_l + origin_l
    map_u = (K[0, 0] * X[..., 0] / X[..., 2] + K[0, 2]).astype(np.float32)
    map_v = (K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]).astype(np.float32)
    right = cv2.remap(texture, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return _rgb(texture), _rgb(right)


def _render_depth_map(texture: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rectified pair (R = I) for a per-pixel depth: right(u) = left(u + d(u)), d = f·B/Z,
    with the right-image disparity found by fixed-point iteration along each row."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    disparity_left = (FOCAL * BASELINE / depth).astype(np.float32)
    d = disparity_left.copy()
    for _ in range(6):
        d = cv2.remap(disparity_left, u + d, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    right = cv2.remap(texture, u + d, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return _rgb(texture), _rgb(right)


def _interior(shape: tuple[int, int], matcher: StereoMatcher) -> tuple[slice, slice]:
    # SGBM cannot match the left band narrower than the largest disparity searched.
    left = matcher.min_disparity + matcher.num_disparities + 8
    return slice(16, shape[0] - 16), slice(left, shape[1] - 16)


def test_disparity_range_covers_the_working_distance() -> None:
    lo, num = disparity_range(FOCAL, BASELINE, 0.06, 0.16)
    assert lo % 16 == 0
    assert num % 16 == 0
    for z in (0.06, 0.08, 0.1, 0.12, 0.16):
        d = FOCAL * BASELINE / z
        assert lo <= d <= lo + num - 1
    assert (lo, num) == (16, 48)


def test_fronto_parallel_plane_at_100_mm_has_median_error_below_2_5_mm() -> None:
    calibration = _calibration()
    left, right = _render_plane(_texture(1), np.array([0.0, 0.0, 1.0]), 0.1, np.eye(3),
                                calibration.T)
    matcher = StereoMatcher(calibration)
    result = matcher.compute(StereoFrame(left, right, stamp=0.0, sequence=0))
    assert result.ok
    assert result.cloud is not None
    rows, cols = _interior((HEIGHT, WIDTH), matcher)
    z = result.cloud[rows, cols, 2]
    assert np.isfinite(z).mean() > 0.9
    assert abs(float(np.nanmedian(z)) - 0.1) <= 0.0025
    assert float(np.nanmedian(np.abs(z - 0.1))) <= 0.0025


def test_tilted_plane_through_a_non_trivial_rectification() -> None:
    R = Rotation.from_euler("xyz", [0.3, -0.6, 0.2], degrees=True).as_matrix()
    T = np.array([-BASELINE, 0.0002, 0.0001])
    calibration = _calibration(R, T)
    normal = Rotation.from_euler("xy", [12.0, -15.0], degrees=True).apply([0.0, 0.0, 1.0])
    offset = 0.1 * normal[2]  # the plane passes through (0, 0, 100 mm)
    left, right = _render_plane(_texture(2), normal, offset, R, T)
    matcher = StereoMatcher(calibration)
    result = matcher.compute(StereoFrame(left, right, stamp=0.0, sequence=0))
    assert result.ok
    assert result.cloud is not None
    # Ground truth in the rectified left frame: the plane rotated by R_left.
    normal_rect = matcher.maps.R_left @ normal
    K_rect = matcher.K_rectified
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    rays = np.stack(((u - K_rect[0, 2]) / K_rect[0, 0], (v - K_rect[1, 2]) / K_rect[1, 1],
                     np.ones_like(u)), axis=-1)
    z_true = offset / (rays @ normal_rect)
    rows, cols = _interior((HEIGHT, WIDTH), matcher)
    error = np.abs(result.cloud[rows, cols, 2] - z_true[rows, cols])
    assert np.isfinite(error).mean() > 0.8
    assert float(np.nanmedian(error)) <= 0.0025


def test_curved_surface_depth() -> None:
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    x_n, y_n = (u - K[0, 2]) / FOCAL, (v - K[1, 2]) / FOCAL
    depth = 0.1 + 0.012 * np.cos(2.0 * x_n) * np.cos(1.5 * y_n) - 0.012 + 0.02 * (x_n**2)
    left, right = _render_depth_map(_texture(3), depth.astype(np.float32))
    matcher = StereoMatcher(_calibration())
    result = matcher.compute(StereoFrame(left, right, stamp=0.0, sequence=0))
    assert result.ok
    assert result.cloud is not None
    rows, cols = _interior((HEIGHT, WIDTH), matcher)
    error = np.abs(result.cloud[rows, cols, 2] - depth[rows, cols])
    assert float(np.nanmedian(error)) <= 0.0025


def test_invalid_pixels_are_nan_never_zero() -> None:
    calibration = _calibration()
    texture = _texture(4)
    texture[200:260, :] = 0.0  # no texture: nothing to match
    left, right = _render_plane(texture, np.array([0.0, 0.0, 1.0]), 0.1, np.eye(3),
                                calibration.T)
    matcher = StereoMatcher(calibration)
    result = matcher.compute(StereoFrame(left, right, stamp=0.0, sequence=0))
    assert result.cloud is not None
    assert result.disparity is not None
    cloud = result.cloud
    invalid = ~np.all(np.isfinite(cloud), axis=2)
    # Left band (beyond the disparity search) and the blank band are unmeasured...
    assert invalid[:, : matcher.min_disparity].all()
    assert invalid[215:245, 150:500].mean() > 0.95
    # ...and reported as NaN in all three coordinates, with NaN disparity, never as zeros.
    assert np.isnan(cloud[invalid]).all()
    assert np.isnan(result.disparity[invalid]).all()
    assert not np.any(np.all(cloud == 0.0, axis=2))
    assert 0.0 < result.valid_fraction < 1.0


def test_wrong_frame_shape_is_an_explicit_no_result() -> None:
    matcher = StereoMatcher(_calibration())
    small = np.zeros((100, 120, 3), dtype=np.uint8)
    result = matcher.compute(StereoFrame(small, small, stamp=0.0, sequence=0))
    assert not result.ok
    assert result.cloud is None
    assert result.error is not None


def test_uniform_images_give_no_cloud_and_say_why() -> None:
    matcher = StereoMatcher(_calibration())
    grey = np.full((HEIGHT, WIDTH, 3), 128, dtype=np.uint8)
    result = matcher.compute(StereoFrame(grey, grey, stamp=0.0, sequence=0))
    assert result.cloud is None
    assert result.error is not None
    assert result.valid_fraction == 0.0


def test_rectification_maps_are_identity_for_an_ideal_pair() -> None:
    maps = rectification_maps(_calibration())
    assert np.allclose(maps.R_left, np.eye(3), atol=1e-9)
    assert np.allclose(maps.K_rectified, K, atol=1e-6)
    assert math.isclose(maps.baseline, BASELINE, rel_tol=1e-9)


def test_explicit_disparity_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="multiple"):
        StereoParams(min_disparity=0, num_disparities=40)
    with pytest.raises(ValueError, match="both"):
        StereoParams(min_disparity=16)
    with pytest.raises(ValueError, match="odd"):
        StereoParams(block_size=4)


def test_cloud_from_depth_back_projects_and_marks_invalid_depth_nan() -> None:
    depth = np.full((HEIGHT, WIDTH), 0.1)
    depth[0, 0], depth[1, 1], depth[2, 2] = np.nan, 0.0, -1.0
    cloud = cloud_from_depth(depth, K)
    assert cloud.shape == (HEIGHT, WIDTH, 3)
    assert np.isnan(cloud[[0, 1, 2], [0, 1, 2]]).all()
    u, v = 500, 100
    expected = 0.1 * np.array([(u - K[0, 2]) / FOCAL, (v - K[1, 2]) / FOCAL, 1.0])
    assert np.allclose(cloud[v, u], expected)
    # Re-projecting the cloud with K lands every valid point on its own pixel.
    proj = cloud[..., :2] / cloud[..., 2:3] * FOCAL + K[:2, 2]
    vv, uu = np.mgrid[0:HEIGHT, 0:WIDTH]
    assert np.allclose(proj[3:, 3:, 0], uu[3:, 3:])
    assert np.allclose(proj[3:, 3:, 1], vv[3:, 3:])
    with pytest.raises(ValueError, match="H×W"):
        cloud_from_depth(np.zeros(5), K)
    with pytest.raises(ValueError, match="3×3"):
        cloud_from_depth(depth, np.eye(2))
