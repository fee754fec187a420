"""What the endoscope can see of an instrument: a geometric model, camera frame, metres.

Two skills need to know what an instrument's own body hides, before they move it:

* ``clear_view`` asks which points of the dissection map the hook's shaft hides;
* ``align`` (``view_tilt``) asks which of the hook's keypoints the camera would see in a
  candidate orientation. Seen nearly down its shaft the PCH shows none but the hook's tip: the
  shaft runs from the wrist to the arm's remote centre of motion (RCM), and where the RCM
  lies 12-27 deg off the camera's line of sight (twin seeds 85-95) the shaft's first 10-20 mm
  cover the clevis and its screws from the camera whatever the wrist does, unless the wrist
  turns the clevis out from behind it (twin oracle seed 90: with the 35 deg lean every
  keypoint but the hook's tip lay 20-30 mm behind the shaft during the cut, the track was lost
  and every round ended after 5 mm of blind travel).

The instrument is a capsule of ``shaft_radius`` from where the shaft begins (``shaft_start``
back along the tool's ``-z`` from the tool point) to the RCM (the arm's base-frame origin,
the dVRK PSM convention), and a clevis whose surface keypoints (the screws, off the tool axis)
face outward. A keypoint is seen when it projects inside the image, no shaft sample nearer the
camera covers it (the sample's disc, ``shaft_radius`` at its depth, reaches its pixel), and,
for a keypoint on the clevis' surface, its outward normal faces the camera. The model is
checked against the twin's renders in ``tests/sim_perception/test_tool_view.py``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from executive.geometry import Pose

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: The nearest a shaft sample is taken to the camera (its image beyond is not meaningful).
NEAR_PLANE = 0.005

#: The PCH's geometry as the skills model it (the dVRK's 8.4 mm shaft; the clevis from the tool
#: point back to where the shaft begins): the defaults of ``clear_view`` and ``align``.
DEFAULT_SHAFT_RADIUS = 0.0042
DEFAULT_SHAFT_START = 0.0095

#: A keypoint this far or further off the tool axis lies on the clevis' surface, and is seen
#: only from the side it faces.
SURFACE_OFFSET = 0.001


def shaft_samples(tip: npt.ArrayLike, rcm: npt.ArrayLike, spacing: float) -> FloatArray:
    """Points every ``spacing`` from ``tip`` toward ``rcm`` (both ends included), camera frame,
    those nearer the camera than :data:`NEAR_PLANE` dropped."""
    a = np.asarray(tip, dtype=np.float64)
    b = np.asarray(rcm, dtype=np.float64)
    n = max(2, math.ceil(float(np.linalg.norm(b - a)) / spacing) + 1)
    samples = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    return np.asarray(samples[samples[:, 2] > NEAR_PLANE], dtype=np.float64)


def project(projection: FloatArray, points: FloatArray) -> FloatArray:
    """Pixels (u, v) of camera-frame ``points`` through the 3×4 ``projection``; NaN behind the
    camera."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    homogeneous = np.hstack([p, np.ones((p.shape[0], 1))]) @ np.asarray(projection).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = homogeneous[:, :2] / homogeneous[:, 2:3]
    uv[~(homogeneous[:, 2] > 0)] = np.nan
    return np.asarray(uv, dtype=np.float64)


def covered_by_shaft(projection: FloatArray, points: FloatArray, shaft: FloatArray,
                     radius: float, margin: float = 0.0, *,
                     in_front_only: bool = False) -> BoolArray:
    """Which of ``points`` (camera frame) the capsule through ``shaft`` (its samples) covers.

    In the image: a point is covered when a sample's disc (``radius`` at the sample's depth)
    comes within ``margin`` (at the point's depth) of the point's pixel; with
    ``in_front_only``, only samples nearer the camera than the point count (a keypoint on the
    tool is not hidden by the shaft behind it; a point on the tissue always lies behind).
    """
    covered = np.zeros(points.shape[0], dtype=bool)
    if points.shape[0] == 0 or shaft.shape[0] == 0:
        return covered
    focal = float(projection[0, 0])
    uv_points = project(projection, points)
    uv_shaft = project(projection, shaft)
    reach = (focal * radius / shaft[:, 2])[None, :] + (focal * margin / points[:, 2])[:, None]
    gaps = np.linalg.norm(uv_points[:, None, :] - uv_shaft[None, :, :], axis=2)
    hits = gaps < reach
    if in_front_only:
        hits &= shaft[None, :, 2] < points[:, None, 2]
    return np.asarray(np.any(hits, axis=1), dtype=bool)


def keypoints_in_view(projection: FloatArray, size: tuple[int, int], pose: Pose,
                      offsets: Mapping[str, npt.ArrayLike], rcm: npt.ArrayLike, *,
                      shaft_start: float, shaft_radius: float) -> dict[str, bool]:
    """Per keypoint (tool-frame ``offsets`` of the tool at ``pose``, camera frame), whether the
    camera would see it; ``size`` is the image's (height, width)."""
    if not offsets:
        return {}
    names = list(offsets)
    local = np.array([np.asarray(offsets[n], dtype=np.float64).reshape(3) for n in names])
    points = np.asarray(pose.apply(local), dtype=np.float64).reshape(-1, 3)
    height, width = size
    uv = project(projection, points)
    with np.errstate(invalid="ignore"):
        seen = ((uv[:, 0] >= 0) & (uv[:, 0] <= width - 1)
                & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1))
    wrist = np.asarray(pose.apply([0.0, 0.0, -shaft_start]), dtype=np.float64).reshape(3)
    shaft = shaft_samples(wrist, rcm, shaft_radius / 2.0)
    seen &= ~covered_by_shaft(projection, points, shaft, shaft_radius, in_front_only=True)
    radial = local.copy()
    radial[:, 2] = 0.0
    on_surface = np.linalg.norm(radial, axis=1) >= SURFACE_OFFSET
    normals = radial @ pose.rotation.T  # outward, camera frame
    facing = np.einsum("ij,ij->i", normals, -points) > 0.0  # the camera sits at the origin
    seen &= ~on_surface | facing
    return {name: bool(s) for name, s in zip(names, seen, strict=True)}
