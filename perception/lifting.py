"""2D image points → 3D by a robust window median over the organised cloud (DESIGN §9).

A keypoint sits on an instrument edge more often than not, so the cloud pixel under it often
mixes instrument and tissue depth, or is NaN. Taking the median of a small window and rejecting
points far from it (a MAD test on the distance to the window median) keeps the instrument's depth
and drops the background's. When too few valid points remain, the answer is NaN: an unmeasured
keypoint is reported as unmeasured, never filled in.

Given the instrument's own mask (``mask``: its label in the twin, the segmentation's
``instrument`` class otherwise), only the window's own pixels count. A keypoint between the
jaws of an open grasper (the FBF's ``Center``) has tissue under it, centimetres behind the
jaws: the plain window median lifts it onto that tissue. With the mask, a window with fewer
than ``min_own_fraction`` own pixels (or fewer than ``min_valid``) is NaN — the keypoint is not
on the instrument's visible surface, so the cloud cannot measure it and the tracker coasts.

Given a ``prior`` (the keypoint's confirmed track, predicted to the frame), a window whose
robust median lies more than ``prior_layer`` in depth from the prior is read as two layers,
and the layer at the prior's depth is measured; with fewer than ``min_valid`` points there,
the keypoint is unmeasured (NaN: the track coasts) rather than measured on the majority. The
window median keeps the majority layer, and a keypoint at a depth step loses to what lies in
front of or behind it:

* twin seed 24: with the hook leaned far over, most of PCH RightScrewTop's window was the
  shaft's rim, 12–17 mm nearer the camera than the screw under the keypoint's pixel; lifted
  there, the only confirmed keypoint moved the believed tip as far and the vision/kinematics
  monitor stopped the run;
* twin seed 30, builtin masks: the same screw's window mixed with the tissue behind the
  learned mask's edge, read 8 mm deep, and the monitor stopped the run.

This is nearest-neighbour association of the measurement with the track, among the depths the
window actually holds: a layer that is not there is never made up. Without a prior (no
confirmed track), a window of the tool's *own* pixels (``mask`` given) whose median lies in
front of a second layer of them (``two_layer_fraction`` of its points more than
``prior_layer`` behind it) is unmeasured: both layers are the tool, and on seed 24 the front
one was the shaft over the keypoint, not the keypoint. Only layers *behind* count: with
either side counted, the PCH anchor in the twin accuracy test's facing pose (seed 1) was
unmeasured on every frame and never tracked. Without a mask the other layer is taken for
background and the majority decides as before. A track that is itself wrong loses its
measurements, coasts and is lost after ``max_missed`` frames; the next one starts from what
the window shows. Cutting the window to the depth of the keypoint's own pixel instead fails
where that pixel is the outlier.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator

from perception.scene import BoolArray, FloatArray

__all__ = ["LiftingParams", "lift_point", "lift_points"]

# Scale from the median absolute deviation to a Gaussian standard deviation.
_MAD_TO_SIGMA = 1.4826


class LiftingParams(BaseModel):
    """Window median settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    window: int = Field(5, ge=1, description="odd side of the square window, pixels")
    mad_threshold: float = Field(3.0, gt=0.0, description="reject beyond this many robust sigmas")
    min_scale: float = Field(
        2e-4,
        ge=0.0,
        description="floor of the robust scale, metres: a window that is mostly one exact depth "
        "(rendered depth) has MAD 0 and would otherwise reject sub-millimetre noise",
    )
    min_valid: int = Field(3, ge=1, description="fewest inlier points for a result")
    min_own_fraction: float = Field(
        0.25,
        ge=0.0,
        le=1.0,
        description="with an instrument mask: fewest own-mask pixels, as a fraction of the "
        "window, for a result (a keypoint between open jaws has none)",
    )

    prior_layer: float = Field(
        0.003,
        gt=0.0,
        description="with a prior: a window median this far in depth from it is a second layer, "
        "and the points within this depth of the prior are measured instead, metres",
    )

    two_layer_fraction: float = Field(
        0.2,
        gt=0.0,
        le=1.0,
        description="with a mask and without a prior: a window with at least this fraction of "
        "its own points (and min_valid) more than prior_layer behind its median holds two "
        "layers of the tool, and the keypoint is unmeasured rather than measured on the front "
        "(majority) one",
    )

    @field_validator("window")
    @classmethod
    def _odd(cls, value: int) -> int:
        if value % 2 == 0:
            raise ValueError(f"window must be odd so it is centred on the pixel, got {value}")
        return value


def _window_points(
    cloud: FloatArray, u: int, v: int, half: int, mask: BoolArray | None, min_own: float
) -> FloatArray:
    h, w = cloud.shape[:2]
    top, bottom = max(0, v - half), min(h, v + half + 1)
    left, right = max(0, u - half), min(w, u + half + 1)
    points = cloud[top:bottom, left:right].reshape(-1, 3)
    keep = np.all(np.isfinite(points), axis=1)
    if mask is not None:
        own = mask[top:bottom, left:right].reshape(-1)
        if np.count_nonzero(own) < min_own * (2 * half + 1) ** 2:
            return points[:0]
        keep &= own
    return points[keep]


def _robust_median(points: FloatArray, params: LiftingParams) -> FloatArray:
    nan = np.full(3, np.nan)
    if points.shape[0] < params.min_valid:
        return nan
    centre = np.median(points, axis=0)
    distance = np.linalg.norm(points - centre, axis=1)
    # MAD of the distances about their own median; a bimodal window (instrument over tissue)
    # has the minority mode far outside it.
    scale = max(_MAD_TO_SIGMA * float(np.median(np.abs(distance - np.median(distance)))),
                params.min_scale)
    inliers = points[distance <= np.median(distance) + params.mad_threshold * scale]
    if inliers.shape[0] < params.min_valid:
        return nan
    return np.asarray(np.median(inliers, axis=0), dtype=np.float64)


def _at_prior_layer(
    points: FloatArray, lifted: FloatArray, prior: FloatArray, params: LiftingParams
) -> FloatArray:
    """``lifted``, or the robust median of the window's layer at the prior's depth (see above)."""
    if not np.isfinite(lifted).all() or abs(lifted[2] - prior[2]) <= params.prior_layer:
        return lifted
    layer = points[np.abs(points[:, 2] - prior[2]) <= params.prior_layer]
    # No layer at the prior: the window's majority contradicts a confirmed track and nothing in
    # it agrees, so the keypoint is unmeasured (the track coasts), not measured on the majority.
    return _robust_median(layer, params)


def lift_point(
    uv: npt.ArrayLike,
    cloud: FloatArray,
    params: LiftingParams | None = None,
    *,
    mask: npt.ArrayLike | None = None,
    prior: npt.ArrayLike | None = None,
) -> FloatArray:
    """The robust 3D position under pixel ``uv = (u, v)``; NaN (3,) when it cannot be measured."""
    priors = None if prior is None else np.asarray(prior, dtype=np.float64).reshape(1, 3)
    lifted: FloatArray = lift_points(np.asarray(uv, dtype=np.float64).reshape(1, 2), cloud, params,
                                     mask=mask, priors=priors)
    return np.asarray(lifted[0], dtype=np.float64)


def lift_points(
    points_uv: npt.ArrayLike,
    cloud: FloatArray,
    params: LiftingParams | None = None,
    *,
    mask: npt.ArrayLike | None = None,
    priors: npt.ArrayLike | None = None,
) -> FloatArray:
    """Lift (K, 2) pixel coordinates (u right, v down; NaN = not detected) to (K, 3) metres.

    ``mask``: H×W bool of the instrument's own pixels; when given, only those are measured.
    ``priors``: (K, 3) expected positions (confirmed tracks predicted to the frame; NaN rows =
    none); a window of two layers is measured at the prior's (module docstring).
    Rows are NaN for undetected keypoints, points outside the image, a cloud that is not H×W×3,
    a mask of another shape, windows with fewer than ``min_valid`` inliers, or (with a mask)
    fewer than ``min_own_fraction`` own pixels.
    """
    params = params or LiftingParams()
    uv = np.asarray(points_uv, dtype=np.float64).reshape(-1, 2)
    out = np.full((uv.shape[0], 3), np.nan)
    cloud = np.asarray(cloud, dtype=np.float64)
    if cloud.ndim != 3 or cloud.shape[2] != 3:
        return out
    h, w = cloud.shape[:2]
    own: BoolArray | None = None
    if mask is not None:
        own = np.asarray(mask, dtype=bool)
        if own.shape != (h, w):
            return out
    prior_rows: FloatArray | None = None
    if priors is not None:
        prior_rows = np.asarray(priors, dtype=np.float64)
        if prior_rows.shape != (uv.shape[0], 3):
            raise ValueError(f"priors must be ({uv.shape[0]}, 3) like the points, "
                             f"got {prior_rows.shape}")
    half = params.window // 2
    for i, (u_f, v_f) in enumerate(uv):
        if not (np.isfinite(u_f) and np.isfinite(v_f)):
            continue
        u, v = round(u_f), round(v_f)
        if not (0 <= u < w and 0 <= v < h):
            continue
        points = _window_points(cloud, u, v, half, own, params.min_own_fraction)
        out[i] = _robust_median(points, params)
        if prior_rows is not None and np.isfinite(prior_rows[i]).all():
            out[i] = _at_prior_layer(points, out[i], prior_rows[i], params)
        elif own is not None and _two_layers(points, out[i], params):
            out[i] = np.nan
    return out


def _two_layers(points: FloatArray, lifted: FloatArray, params: LiftingParams) -> bool:
    """Whether a window measured with no prior holds a second depth layer of the tool behind
    the one its median took.

    Which layer the keypoint is on, only a prior can tell (module docstring); without one the
    majority was taken, and a new track started there. Twin seed 24: PCH RightScrewTop lifted
    12-13 mm nearer the camera, onto the tool's own shaft in front of it, as a new track,
    confirmed three frames later, and the vision/kinematics monitor stopped the run; with this
    rule the run went on and finished. (Seed 56's TipHook, 28 mm off, is not this case: its
    whole window lay on the shaft, one layer; see docs/status.md.)
    """
    if not np.isfinite(lifted).all() or points.shape[0] == 0:
        return False
    off = points[:, 2] - lifted[2] > params.prior_layer  # own pixels behind the median
    count = int(np.count_nonzero(off))
    return count >= params.min_valid and count >= params.two_layer_fraction * points.shape[0]
