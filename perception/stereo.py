"""Stereo pair → organised point cloud in the left rectified camera frame (DESIGN §9).

The pipeline is the classic OpenCV one: rectify both images with maps computed once from the
calibration, match them with semi-global block matching (SGBM), and reproject the disparity
through the rectification's ``Q`` matrix. The result is an organised H×W×3 cloud in metres in
``ecm_left`` (the left *rectified* camera), with NaN wherever no depth was measured — never zero,
because a zero point is a plausible-looking lie at the camera centre.

Disparity range. The dVRK endoscope has a baseline of about 5 mm and works at 80–120 mm. With
``d = f·B/Z`` and a focal length of about 600 px at 640×512, the disparities of interest lie
between about 25 px (120 mm) and 38 px (80 mm). Rather than hard-coding a range for one focal
length, :class:`StereoParams` states the *working depth range* (60–160 mm by default, a margin
around 80–120 mm) and the matcher derives ``minDisparity`` and ``numDisparities`` from the
calibration: for f = 600 px this gives ``minDisparity = 16`` and ``numDisparities = 48``
(16–63 px, i.e. 48–190 mm, the range rounded out to SGBM's multiples of 16). A
shifted, narrow search is both faster (SGBM's cost is linear in the number of disparities) and
more robust (a wrong match outside the working range cannot be chosen at all).

Block size. 5 px: tissue is smooth and weakly textured, so 3 px windows are noisy on specular
highlights, while 7–9 px windows blur depth across the gallbladder/liver edge, which is exactly
where the boundary lies. SGBM's smoothness penalties ``P1 = 8·3·b²`` and ``P2 = 32·3·b²`` (the
values OpenCV's documentation recommends for 3-channel images) carry the regularisation instead.

Texture. SGBM's smoothness term fills textureless patches (specular highlights, saturated
tissue) with disparities propagated from around them; pixels whose block window has a grey-level
standard deviation below ``min_texture_std`` are therefore reported as unmeasured.

Depth resolution. ``dZ = Z²/(f·B)·dd``: at 100 mm, one pixel of disparity is about 3.3 mm of
depth, so the 1/16-px sub-pixel disparity of SGBM is what makes millimetre accuracy possible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from perception.scene import FloatArray, StereoCalibration, StereoFrame

__all__ = [
    "RectificationMaps",
    "StereoCloud",
    "StereoMatcher",
    "StereoParams",
    "cloud_from_depth",
    "disparity_range",
    "rectification_maps",
    "reproject_disparity",
]

_SGBM_MODES: dict[str, int] = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh": cv2.STEREO_SGBM_MODE_HH,
}


class StereoParams(BaseModel):
    """SGBM settings; see the module docstring for why these defaults.

    ``num_disparities``/``min_disparity`` are derived from the calibration and
    ``min_depth``/``max_depth`` unless both are given explicitly.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_depth: float = Field(0.06, gt=0.0, description="nearest depth searched, metres")
    max_depth: float = Field(0.16, gt=0.0, description="farthest depth searched, metres")
    min_disparity: int | None = Field(None, ge=0)
    num_disparities: int | None = Field(None, gt=0, multiple_of=16)
    block_size: int = Field(5, ge=1, le=11)
    uniqueness_ratio: int = Field(10, ge=0, le=100)
    speckle_window_size: int = Field(100, ge=0)
    speckle_range: int = Field(2, ge=0, description="in disparity pixels (scaled by 16 inside)")
    disp12_max_diff: int = Field(1, ge=-1)
    pre_filter_cap: int = Field(31, ge=1, le=63)
    min_texture_std: float = Field(
        1.0,
        ge=0.0,
        description="grey-level std in the block window below which a pixel is unmeasured: SGBM's "
        "smoothness term otherwise fills textureless patches (specular highlights, saturated "
        "tissue) with disparities propagated from their surroundings",
    )
    mode: Literal["sgbm", "sgbm_3way", "hh"] = "sgbm_3way"

    @model_validator(mode="after")
    def _check(self) -> StereoParams:
        if self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd, got {self.block_size}")
        if self.min_depth >= self.max_depth:
            raise ValueError(f"min_depth {self.min_depth} must be below max_depth {self.max_depth}")
        if (self.min_disparity is None) != (self.num_disparities is None):
            raise ValueError("give both min_disparity and num_disparities, or neither")
        return self


@dataclass(frozen=True)
class RectificationMaps:
    """Everything rectification gives, computed once per calibration.

    Attributes:
        map_left, map_right: (map1, map2) pairs for ``cv2.remap`` (fixed-point CV_16SC2, the
            fastest format for remapping).
        R_left: rotation from the unrectified to the rectified left camera (points in the
            original left frame map to ``R_left @ p`` in ``ecm_left``).
        P_left: 3×4 projection of the rectified left camera; ``P_left[:, :3]`` is its K.
        Q: 4×4 disparity-to-depth matrix.
        image_size: (width, height).
    """

    map_left: tuple[npt.NDArray[np.int16], npt.NDArray[np.uint16]]
    map_right: tuple[npt.NDArray[np.int16], npt.NDArray[np.uint16]]
    R_left: FloatArray
    P_left: FloatArray
    Q: FloatArray
    image_size: tuple[int, int]

    @property
    def K_rectified(self) -> FloatArray:  # noqa: N802 - the matrix is K in every reference
        """Intrinsics of the rectified left camera (the camera the cloud lives in)."""
        return np.ascontiguousarray(self.P_left[:, :3])

    @property
    def focal_length(self) -> float:
        return float(self.P_left[0, 0])

    @property
    def baseline(self) -> float:
        """Baseline from ``Q`` (``Q[3, 2] = -1/Tx``), metres."""
        return float(1.0 / abs(self.Q[3, 2]))


@dataclass(frozen=True)
class StereoCloud:
    """The result of one stereo computation; ``cloud is None`` means nothing was measured.

    Attributes:
        cloud: H×W×3 float64 metres in ``ecm_left``, NaN where invalid; ``None`` on error.
        disparity: H×W float32 disparity in pixels, NaN where invalid; ``None`` on error.
        valid_fraction: fraction of pixels with a finite point.
        error: why there is no cloud, or ``None``.
    """

    cloud: FloatArray | None
    disparity: npt.NDArray[np.float32] | None
    valid_fraction: float
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def rectification_maps(calibration: StereoCalibration) -> RectificationMaps:
    """Rectify a calibrated pair (``CALIB_ZERO_DISPARITY``, ``alpha=0``: only valid pixels)."""
    size = (int(calibration.image_size[0]), int(calibration.image_size[1]))
    R1, R2, P1, P2, Q, _roi1, _roi2 = cv2.stereoRectify(
        calibration.K_left,
        calibration.D_left,
        calibration.K_right,
        calibration.D_right,
        size,
        calibration.R,
        calibration.T.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0.0,
    )
    map_left = cv2.initUndistortRectifyMap(
        calibration.K_left, calibration.D_left, R1, P1, size, cv2.CV_16SC2
    )
    map_right = cv2.initUndistortRectifyMap(
        calibration.K_right, calibration.D_right, R2, P2, size, cv2.CV_16SC2
    )
    return RectificationMaps(
        map_left=(np.asarray(map_left[0], np.int16), np.asarray(map_left[1], np.uint16)),
        map_right=(np.asarray(map_right[0], np.int16), np.asarray(map_right[1], np.uint16)),
        R_left=np.asarray(R1, dtype=np.float64),
        P_left=np.asarray(P1, dtype=np.float64),
        Q=np.asarray(Q, dtype=np.float64),
        image_size=size,
    )


def disparity_range(
    focal_length: float, baseline: float, min_depth: float, max_depth: float
) -> tuple[int, int]:
    """``(minDisparity, numDisparities)`` covering ``[min_depth, max_depth]``.

    ``minDisparity`` is rounded down to a multiple of 16 and ``numDisparities`` up to one (SGBM
    requires the latter; the former keeps the search aligned for readability of the numbers).
    """
    d_far = focal_length * baseline / max_depth
    d_near = focal_length * baseline / min_depth
    min_disparity = max(0, math.floor(d_far / 16.0) * 16)
    num = math.ceil((d_near - min_disparity + 1.0) / 16.0) * 16
    return min_disparity, max(16, num)


def reproject_disparity(
    disparity: npt.NDArray[np.float32],
    Q: FloatArray,
    min_depth: float = 0.0,
    max_depth: float = math.inf,
) -> FloatArray:
    """Disparity (pixels, NaN or ≤ 0 where invalid) → H×W×3 float64 cloud, NaN where invalid."""
    disparity = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(disparity) & (disparity > 0.0)
    safe = np.where(valid, disparity, np.float32(1.0))
    xyz = cv2.reprojectImageTo3D(safe, Q.astype(np.float64), handleMissingValues=False)
    cloud = xyz.astype(np.float64)
    z = cloud[..., 2]
    valid &= np.isfinite(z) & (z >= min_depth) & (z <= max_depth)
    cloud[~valid] = np.nan
    return cloud


def cloud_from_depth(depth: npt.ArrayLike, K: npt.ArrayLike) -> FloatArray:
    """Organised cloud from a metric z-depth image and pinhole intrinsics ``K``.

    For tests and for the simulator's rendered depth. Pixels whose depth is NaN, infinite or
    not positive give NaN points.

    Raises:
        ValueError: ``depth`` is not 2-D or ``K`` is not a finite 3×3 matrix with positive
            focal lengths — a programming error, not bad data.
    """
    depth_arr = np.asarray(depth, dtype=np.float64)
    K_arr = np.asarray(K, dtype=np.float64)
    if depth_arr.ndim != 2:
        raise ValueError(f"depth must be H×W, got shape {depth_arr.shape}")
    finite = K_arr.shape == (3, 3) and bool(np.all(np.isfinite(K_arr)))
    if not finite or min(K_arr[0, 0], K_arr[1, 1]) <= 0:
        raise ValueError("K must be a finite 3×3 intrinsic matrix with positive focal lengths")
    h, w = depth_arr.shape
    fx, fy, cx, cy, skew = K_arr[0, 0], K_arr[1, 1], K_arr[0, 2], K_arr[1, 2], K_arr[0, 1]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = np.where(np.isfinite(depth_arr) & (depth_arr > 0.0), depth_arr, np.nan)
    y_n = (v - cy) / fy
    x_n = (u - cx - skew * y_n) / fx
    return np.stack((x_n * z, y_n * z, z), axis=-1)


class StereoMatcher:
    """Rectification maps and an SGBM matcher for one calibration, built once.

    ``__init__`` computes the maps (tens of milliseconds) so that :meth:`compute` does only
    remap + match + reproject per frame.
    """

    def __init__(self, calibration: StereoCalibration, params: StereoParams | None = None) -> None:
        self.params = params or StereoParams()
        self.calibration = calibration
        self.maps = rectification_maps(calibration)
        if self.params.min_disparity is not None and self.params.num_disparities is not None:
            self.min_disparity, self.num_disparities = (
                self.params.min_disparity,
                self.params.num_disparities,
            )
        else:
            self.min_disparity, self.num_disparities = disparity_range(
                self.maps.focal_length,
                self.maps.baseline,
                self.params.min_depth,
                self.params.max_depth,
            )
        b = self.params.block_size
        self._sgbm = cv2.StereoSGBM.create(
            minDisparity=self.min_disparity,
            numDisparities=self.num_disparities,
            blockSize=b,
            P1=8 * 3 * b * b,
            P2=32 * 3 * b * b,
            disp12MaxDiff=self.params.disp12_max_diff,
            preFilterCap=self.params.pre_filter_cap,
            uniquenessRatio=self.params.uniqueness_ratio,
            speckleWindowSize=self.params.speckle_window_size,
            speckleRange=self.params.speckle_range * 16,
            mode=_SGBM_MODES[self.params.mode],
        )

    @property
    def K_rectified(self) -> FloatArray:  # noqa: N802 - the matrix is K in every reference
        return self.maps.K_rectified

    def rectify(
        self, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8]
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
        """Rectify an unrectified pair with the cached maps."""
        left_r = cv2.remap(left, *self.maps.map_left, interpolation=cv2.INTER_LINEAR)
        right_r = cv2.remap(right, *self.maps.map_right, interpolation=cv2.INTER_LINEAR)
        return np.asarray(left_r, dtype=np.uint8), np.asarray(right_r, dtype=np.uint8)

    def disparity_rectified(
        self, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8]
    ) -> npt.NDArray[np.float32]:
        """SGBM on an already rectified pair: float32 pixels, NaN where SGBM found no match."""
        raw = np.asarray(self._sgbm.compute(left, right), dtype=np.int16)
        disparity: npt.NDArray[np.float32] = raw.astype(np.float32) / np.float32(16.0)
        # SGBM marks failures with (minDisparity - 1) * 16; anything at or below the search's
        # lower end is a failure, not a far point.
        disparity[raw < self.min_disparity * 16] = np.nan
        return disparity

    def compute(self, frame: StereoFrame) -> StereoCloud:
        """Rectify, match and reproject one frame; a bad frame gives ``cloud=None`` and why."""
        width, height = self.maps.image_size
        left, right = np.asarray(frame.left), np.asarray(frame.right)
        expected = (height, width, 3)
        if left.shape != expected or right.shape != expected:
            return StereoCloud(
                None, None, 0.0, f"frame shape {left.shape} does not match calibration {expected}"
            )
        if left.dtype != np.uint8 or right.dtype != np.uint8:
            return StereoCloud(None, None, 0.0, f"frame dtype {left.dtype} is not uint8")
        left_r, right_r = self.rectify(left, right)
        disparity = self.disparity_rectified(left_r, right_r)
        if self.params.min_texture_std > 0.0:
            disparity[~self.textured(left_r)] = np.nan
        return self.cloud_from_disparity(disparity)

    def textured(self, image: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
        """Pixels whose block window has enough grey-level variation to be matched at all."""
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
        size = (self.params.block_size, self.params.block_size)
        mean = cv2.boxFilter(gray, -1, size)
        mean_sq = cv2.boxFilter(gray * gray, -1, size)
        variance = np.maximum(mean_sq - mean * mean, 0.0)
        return np.asarray(variance >= self.params.min_texture_std**2, dtype=np.bool_)

    def cloud_from_disparity(self, disparity: npt.NDArray[np.float32]) -> StereoCloud:
        """Reproject a rectified disparity image, limited to the working depth range."""
        cloud = reproject_disparity(
            disparity, self.maps.Q, self.params.min_depth, self.params.max_depth
        )
        valid = np.isfinite(cloud[..., 2])
        disparity = np.where(valid, disparity, np.float32(np.nan)).astype(np.float32)
        fraction = float(valid.mean()) if valid.size else 0.0
        if not valid.any():
            return StereoCloud(None, disparity, 0.0, "no valid disparity in the working range")
        return StereoCloud(cloud, disparity, fraction)
