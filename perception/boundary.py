"""Gallbladder/liver boundary, skeleton, surface frame and grasp point (paper §III-B, DESIGN §9).

Input: boolean masks of the gallbladder, the liver and (optionally) the liver bed, and the
organised point cloud of the same frame. Output: one :class:`BoundaryResult`, which is either a
measurement or an explicit no-result with ``error`` set — bad data never raises into the caller.

Pipeline and the reasons behind each step:

1. **Largest component, holes filled.** ``cv2.findContours(RETR_EXTERNAL)`` gives the outer
   contour of every component in one pass (much cheaper than a labelling pass); the largest one
   is redrawn filled, which removes holes (specular highlights, instruments over the organ).
2. **Crop and downsample.** Lee's skeleton costs about 30 ms on a full 640×512 frame but only
   depends on the mask near the organ, so it runs on the bounding box (+ margin), downsampled by
   an integer factor so that the longer side is about ``skeleton_max_side_px`` — never so far
   that the narrower side drops below ``skeleton_min_width_px``. The skeleton only decides the
   side and the grasp centre, where one or two pixels do not matter; the *boundary* is always
   taken from the full-resolution contour.
3. **Main medial path.** Lee's skeleton has spurs wherever the contour is bumpy. The longest
   geodesic path of the skeleton graph (two Dijkstra sweeps; exact on a tree, which the skeleton
   of a hole-free mask is up to tiny 8-connectivity loops) is the medial axis the paper means.
4. **Adjacency, locally.** The published implementation keeps contour points inside a ±60° cone
   around the PCA axis, measured from the centre; near the two ends of the attached arc the
   direction from the centre leaves the cone, so it misses them (about half of the interface).
   Here every contour pixel is tested on its own: rays are cast from it along its *outward
   contour normal* (± ``adjacency_cone_deg``) and the first liver or liver-bed pixels hit must
   lie within ``adjacency_distance`` (5 mm) **in 3D**. The 3D test rejects occluding edges (a
   free gallbladder edge lying over the liver, centimetres above it); the normal test rejects
   contour points that merely run alongside the liver past the end of the attachment.
5. **Side.** Adjacent points are grouped into contiguous runs along the contour (gaps shorter
   than ``merge_gap`` bridged). If runs lie on both sides of the skeleton's principal axis, the
   side with more contact is kept (or the configured side) — PCA only resolves ambiguity, it does
   not cut the attached arc.
6. **Order.** Points are ordered clockwise as seen by the camera (the contour is oriented so),
   starting after the largest gap, so the sequence runs from one end of the interface to the
   other — the paper's "clockwise from the centre".
7. **Surface frame** by PCA of the cloud between the skeleton and the boundary (the gallbladder
   pixels on the boundary side, within the boundary's extent along the axis): normal = least
   variance axis, towards the camera; secondary = the in-plane axis closer to the
   skeleton→boundary direction, pointing that way (the paper's "realignment"); primary =
   secondary × normal, so the frame is right-handed. By default (``frame_axes: boundary``) the
   in-plane axes are turned to run along and square to the boundary's principal line, so that
   the pull along -secondary is square to the boundary (see :func:`_surface_frame`).
8. **Deviation** = mean distance of the boundary points from their principal line, weighted by
   the arc length each point stands for, so that 8-connected pixel steps (1 or √2 apart) do not
   bias it. ``deviation_max`` is the largest unweighted distance.
9. **Grasp point**: the surface point nearest to the point ``grasp_fraction`` of the way from the
   skeleton to the boundary, moved ``grasp_offset`` along the grasping direction (into the
   surface, ``-normal``). By default from the skeleton point level with the boundary's middle to
   that middle (``grasp_toward``, see :func:`_grasp_line`).

:func:`extract_boundary_naive` runs the same pipeline on the full frame without crop or
downsampling; it is the baseline of ``benchmarks/bench_boundary.py``.
"""

from __future__ import annotations

import enum
import heapq
import math
from dataclasses import dataclass, field, replace
from itertools import pairwise
from typing import Any, Literal, TypeVar, cast

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree
from skimage.morphology import skeletonize

from perception.scene import BoolArray, FloatArray, SurfaceFrame, as_boundary_prior

__all__ = [
    "BoundaryParams",
    "BoundaryQuality",
    "BoundaryResult",
    "extract_boundary",
    "extract_boundary_naive",
]

IntArray = npt.NDArray[np.int64]
_Array = TypeVar("_Array", bound=np.ndarray[Any, Any])

_BED = 3  # liver-bed code in the adjacency rays' pixel coding

_EMPTY3 = np.zeros((0, 3))
_EMPTY2 = np.zeros((0, 2), dtype=np.int64)


class BoundaryQuality(str, enum.Enum):
    """How far a :class:`BoundaryResult` can be trusted."""

    OK = "ok"
    DEGRADED = "degraded"  # a result, with something weak: see ``notes``
    NONE = "none"  # no boundary: see ``error``


class BoundaryParams(BaseModel):
    """Thresholds of the boundary extractor (SI units)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    adjacency_distance: float = Field(
        0.005, gt=0.0, description="contour point to liver/liver bed, 3D, metres (paper: 5 mm)"
    )
    adjacency_cone_deg: float = Field(
        15.0, ge=0.0, le=60.0, description="rays at ±this angle around the outward normal"
    )
    min_gallbladder_area_px: int = Field(150, ge=1)
    crop_margin_px: int = Field(3, ge=1)
    skeleton_max_side_px: int = Field(80, ge=16, description="target longer side for Lee")
    skeleton_min_width_px: int = Field(12, ge=3, description="never downsample below this")
    side: Literal["auto", "right", "left"] = Field(
        "auto", description="side of the skeleton to keep; auto = the side with more contact"
    )
    side_ambiguity_ratio: float = Field(
        0.5, gt=0.0, le=1.0, description="contact on the other side above this fraction: noted"
    )
    merge_gap: float = Field(0.003, ge=0.0, description="bridge contact gaps up to this, metres")
    two_sided_fraction: float = Field(
        0.25,
        gt=0.0,
        le=0.5,
        description="a contact run with at least this fraction on each side of the skeleton is "
        "split by side (organ surrounded by liver); below it, the run wraps a tip and stays whole",
    )
    min_run_points: int = Field(3, ge=1, description="drop contact runs shorter than this")
    tangent_half_window: int = Field(4, ge=1, description="contour points each side for normals")
    max_ray_px: int = Field(150, ge=2)
    min_boundary_points: int = Field(5, ge=1, description="fewer: quality DEGRADED")
    frame_stride_px: int = Field(3, ge=1, description="pixel stride of the frame's PCA sample")
    frame_inner_margin: float = Field(
        0.15, ge=0.0, lt=1.0, description="skip this fraction of the skeleton-boundary distance"
    )
    min_frame_points: int = Field(20, ge=4)
    end_corner_deg: float = Field(
        35.0,
        gt=0.0,
        le=180.0,
        description="the interface ends where the contour turns by more than this over "
        "end_corner_chord on each side (180: never)",
    )
    end_corner_chord: float = Field(
        0.003, gt=0.0, description="chord each side of a contour point for its turning, m"
    )
    end_corner_wide_chord: float = Field(
        0.006, ge=0.0,
        description="the turning is also measured between chords this long (m): a corner "
        "rounded over two bends, each under end_corner_deg at end_corner_chord, turns by more "
        "over the wider chords (0: no such test)",
    )
    end_corner_span: float = Field(
        0.020,
        ge=0.0,
        description="a corner ends the interface only if the contour also turns by more than "
        "end_corner_deg between chords this long on each side (clipped to the run), m; a step "
        "in the attached edge turns and turns back within it (0: no such test)",
    )
    end_piece_along_deg: float = Field(
        45.0, ge=0.0, lt=90.0,
        description="a piece of contact beyond an end corner whose chord lies within this of "
        "the skeleton's axis runs on along the organ's side (a fold's step in the attached "
        "edge), not round its end, and stays in the boundary (0: never)",
    )
    occluder_merge_px: int = Field(
        2, ge=0, description="gallbladder pieces this close to a shared instrument are one organ"
    )
    occlusion_note_fraction: float = Field(
        0.05, ge=0.0, le=1.0, description="this much of the contour occluded: DEGRADED, noted"
    )
    grasp_fraction: float = Field(0.5, ge=0.0, le=1.0)
    grasp_toward: Literal["middle", "nearest"] = Field(
        "middle",
        description="the grasp lies between the boundary's middle and the skeleton point level "
        "with it (middle), or between the skeleton's centre and the boundary point nearest it",
    )
    grasp_offset: float = Field(0.0, description="along the grasping direction (-normal), m")
    frame_axes: Literal["boundary", "pca"] = Field(
        "boundary",
        description="in-plane axes of the surface frame: along/square to the boundary's line, "
        "or the region's own PCA axes (the paper)",
    )
    liver_bed_ends: Literal["trim", "keep"] = Field(
        "trim",
        description="trim: the boundary ends where the liver bed begins (the gallbladder's edge "
        "beside the bed it was dissected from is free); keep: bed counts as liver throughout",
    )
    min_attached_run: float = Field(
        0.003, gt=0.0,
        description="with liver_bed_ends=trim, the boundary spans the stretches beside liver at "
        "least this long (m); shorter ones beyond the bed are the free edge around a tip",
    )
    prior_radius: float = Field(
        0.005, ge=0.0,
        description="a contact point within this of the prior (where the executive knows the "
        "boundary was attached and not yet cut) supports it, m; the side and the piece between "
        "end corners are then the ones the prior supports most (0: the prior is ignored)",
    )
    prior_min_points: int = Field(
        5, ge=1, description="the prior decides only where this many contact points support it",
    )


@dataclass(frozen=True)
class BoundaryResult:
    """Everything the extractor measured, or why it could not.

    Attributes:
        skeleton_points: (N, 3) main medial path, in order from one end to the other.
        skeleton_pixels: (N, 2) their (u, v) pixels.
        boundary_points: (M, 3) attached interface, clockwise as seen by the camera.
        boundary_pixels: (M, 2) their (u, v) pixels.
        surface_frame: PCA frame between skeleton and boundary, or ``None``.
        deviation_mean: arc-length weighted mean distance of the boundary from its PCA line, m.
        deviation_max: largest such distance, m.
        grasp_point: (3,) or ``None``.
        side: which side of the skeleton (as seen in the image) the boundary lies on.
        contour_points: full-resolution contour pixels of the gallbladder.
        adjacent_points: contour pixels that passed the 3D adjacency test (both sides).
        occluded_points: contour pixels hidden by an instrument (neither boundary nor free).
        bed_trimmed_points: boundary points beside liver bed at the interface's ends, dropped
            (``BoundaryParams.liver_bed_ends``).
        prior_points: finite points of the prior the extractor was given (0: none).
        prior_support: of the boundary's points, those within ``prior_radius`` of the prior.
        side_by_prior: the note saying the prior chose the side against the paper's rule, or
            ``None`` (it is in ``notes`` too).
        cloud_valid_fraction: fraction of (sampled) gallbladder pixels with a finite point.
        quality: OK, DEGRADED (see ``notes``) or NONE (see ``error``).
        error: why there is no boundary, or ``None``.
        notes: what is weak about a result that exists.
    """

    skeleton_points: FloatArray = field(default_factory=lambda: _EMPTY3.copy())
    skeleton_pixels: IntArray = field(default_factory=lambda: _EMPTY2.copy())
    boundary_points: FloatArray = field(default_factory=lambda: _EMPTY3.copy())
    boundary_pixels: IntArray = field(default_factory=lambda: _EMPTY2.copy())
    surface_frame: SurfaceFrame | None = None
    deviation_mean: float | None = None
    deviation_max: float | None = None
    grasp_point: FloatArray | None = None
    side: Literal["right", "left"] | None = None
    contour_points: int = 0
    adjacent_points: int = 0
    occluded_points: int = 0
    bed_trimmed_points: int = 0
    prior_points: int = 0
    prior_support: int = 0
    side_by_prior: str | None = None
    cloud_valid_fraction: float = 0.0
    quality: BoundaryQuality = BoundaryQuality.NONE
    error: str | None = None
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("skeleton_points", "skeleton_pixels", "boundary_points", "boundary_pixels",
                     "grasp_point"):
            value = getattr(self, name)
            if value is not None:
                value = np.array(value)
                value.flags.writeable = False
                object.__setattr__(self, name, value)

    @property
    def ok(self) -> bool:
        """A boundary was measured (possibly DEGRADED)."""
        return self.error is None

    @property
    def skeleton_count(self) -> int:
        return int(self.skeleton_points.shape[0])

    @property
    def boundary_count(self) -> int:
        return int(self.boundary_points.shape[0])


def extract_boundary(
    gallbladder: npt.ArrayLike,
    liver: npt.ArrayLike,
    liver_bed: npt.ArrayLike | None,
    cloud: npt.ArrayLike,
    params: BoundaryParams | None = None,
    *,
    instruments: npt.ArrayLike | None = None,
    prior: npt.ArrayLike | None = None,
) -> BoundaryResult:
    """Boundary extraction with crop and downsampled skeleton (the production path).

    ``prior``: (K, 3) points in the cloud's frame where the caller knows the boundary was
    attached and is not yet cut (the executive's dissection map, ``skills.dissection_map``).
    The paper's rules pick the side of the skeleton with more liver contact and, here, the
    longest piece between the interface's end corners; once part of the interface is cut, the
    freed sac lies on the liver along its other edge too, and that edge can win as the longest
    piece (twin seeds 97 and 113 with the builtin masks: attachments held where the dissection
    map's uncut points lay while every Scene showed the free far edge as the boundary, 40
    passes without a cut). With
    a prior, the side and the piece are those with the most contact points within
    ``prior_radius`` of it, where at least ``prior_min_points`` are; otherwise the paper's.
    """
    return _extract(gallbladder, liver, liver_bed, cloud, params or BoundaryParams(),
                    instruments, fast=True, prior=prior)


def extract_boundary_naive(
    gallbladder: npt.ArrayLike,
    liver: npt.ArrayLike,
    liver_bed: npt.ArrayLike | None,
    cloud: npt.ArrayLike,
    params: BoundaryParams | None = None,
    *,
    instruments: npt.ArrayLike | None = None,
    prior: npt.ArrayLike | None = None,
) -> BoundaryResult:
    """The same pipeline with a full-frame Lee skeleton, no crop, no downsampling (baseline)."""
    return _extract(gallbladder, liver, liver_bed, cloud, params or BoundaryParams(),
                    instruments, fast=False, prior=prior)


# --------------------------------------------------------------------------------------------
# Pipeline
# --------------------------------------------------------------------------------------------


def _as_mask(value: npt.ArrayLike | None, shape: tuple[int, int], name: str) -> BoolArray | str:
    if value is None:
        return np.zeros(shape, dtype=bool)
    mask = np.asarray(value)
    if mask.shape != shape:
        return f"{name} mask shape {mask.shape} does not match the cloud {shape}"
    if mask.dtype != np.bool_:
        if not np.issubdtype(mask.dtype, np.number):
            return f"{name} mask has dtype {mask.dtype}, expected bool"
        # NaN compares unequal to 0, so a NaN-filled float mask would read as all-True.
        mask = np.nan_to_num(mask.astype(np.float64), nan=0.0) != 0
    return np.ascontiguousarray(mask)


def _extract(
    gallbladder: npt.ArrayLike,
    liver: npt.ArrayLike,
    liver_bed: npt.ArrayLike | None,
    cloud_in: npt.ArrayLike,
    params: BoundaryParams,
    instruments: npt.ArrayLike | None,
    *,
    fast: bool,
    prior: npt.ArrayLike | None = None,
) -> BoundaryResult:
    cloud = np.asarray(cloud_in)
    if cloud.ndim != 3 or cloud.shape[2] != 3 or not np.issubdtype(cloud.dtype, np.floating):
        return BoundaryResult(error=f"cloud must be a float H×W×3 array, got {cloud.shape}")
    prior_points = _prior_points(prior)
    if isinstance(prior_points, str):
        return BoundaryResult(error=prior_points)
    shape = (int(cloud.shape[0]), int(cloud.shape[1]))
    masks: list[BoolArray] = []
    for name, value in (("gallbladder", gallbladder), ("liver", liver), ("liver_bed", liver_bed),
                        ("instruments", instruments)):
        mask = _as_mask(value, shape, name)
        if isinstance(mask, str):
            return BoundaryResult(error=mask)
        masks.append(mask)
    gb_mask, liver_mask, bed_mask, occluder = masks
    attached_to = liver_mask | bed_mask
    occluded = instruments is not None and bool(occluder.any())
    if occluded:
        occluder = occluder & ~gb_mask
        attached_to &= ~occluder

    # 1. Largest outer contour; holes are filled by redrawing it.
    contours, _ = cv2.findContours(
        gb_mask.view(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
    )
    if not contours:
        return BoundaryResult(error="gallbladder mask is empty")
    contour_cv = max(contours, key=lambda c: (cv2.contourArea(c), len(c)))
    if occluded:
        contour_cv = _merge_occluded_pieces(contours, contour_cv, gb_mask, occluder, params)
    x, y, w, h = cv2.boundingRect(contour_cv)
    if fast:
        m = params.crop_margin_px
        x0, y0 = max(0, x - m), max(0, y - m)
        x1, y1 = min(shape[1], x + w + m), min(shape[0], y + h + m)
    else:
        x0, y0, x1, y1 = 0, 0, shape[1], shape[0]
    filled = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    cv2.drawContours(filled, [contour_cv], -1, 1, thickness=cv2.FILLED, offset=(-x0, -y0))
    area = int(np.count_nonzero(filled))
    if area < params.min_gallbladder_area_px:
        return BoundaryResult(
            error=f"gallbladder mask too small ({area} px < {params.min_gallbladder_area_px} px)"
        )

    # 2-3. Skeleton on the (cropped, downsampled) filled mask, reduced to its main path.
    factor = _downsample_factor(filled.shape, params) if fast else 1
    skel_px = _main_skeleton_path(filled, factor, x0, y0)
    skel_px = skel_px[filled[skel_px[:, 1] - y0, skel_px[:, 0] - x0] > 0]
    if skel_px.shape[0] == 0:
        return BoundaryResult(error="gallbladder skeleton is empty")
    skel_xyz_all = cloud[skel_px[:, 1], skel_px[:, 0]].astype(np.float64)
    skel_valid = np.all(np.isfinite(skel_xyz_all), axis=1)
    if occluded:  # the cloud there is the instrument, not the organ
        skel_valid &= ~occluder[skel_px[:, 1], skel_px[:, 0]]
    skeleton_pixels = skel_px[skel_valid]
    skeleton_points = skel_xyz_all[skel_valid]

    # Valid-cloud fraction on a strided sample of the organ (a quality figure for guards).
    sample_px = _strided_mask_pixels(filled, params.frame_stride_px, x0, y0)
    sample_xyz = cloud[sample_px[:, 1], sample_px[:, 0]].astype(np.float64)
    sample_valid = np.all(np.isfinite(sample_xyz), axis=1)
    if occluded:
        sample_valid &= ~occluder[sample_px[:, 1], sample_px[:, 0]]
    valid_fraction = float(sample_valid.mean()) if sample_valid.size else 0.0
    # The skeleton of the organ with the instruments over it filled in can run under them for
    # its whole length (twin seed 92, oracle: the forceps' shaft over the sac, 46 000 px of
    # instrument inside the hull of 9 000 px of visible organ; "no valid 3D point" 36 times in
    # a row and no round could start). The boundary is still measured on the visible contour;
    # only what needs the skeleton in 3D — the surface frame and the grasp point — is not.
    skeleton_hidden = (skeleton_points.shape[0] == 0 and occluded
                       and bool(np.all(np.isfinite(skel_xyz_all), axis=1).any()))
    if skeleton_points.shape[0] == 0 and not skeleton_hidden:
        return BoundaryResult(
            skeleton_pixels=skel_px,
            cloud_valid_fraction=valid_fraction,
            error="no valid 3D point on the gallbladder skeleton (cloud is NaN there)",
        )

    # 4. Contour, clockwise as seen by the camera, lifted to 3D.
    contour = contour_cv.reshape(-1, 2).astype(np.int64)
    if _signed_area(contour) < 0:  # positive shoelace area in (u, v-down) = clockwise on screen
        contour = contour[::-1].copy()
    contour_xyz = cloud[contour[:, 1], contour[:, 0]].astype(np.float64)
    contour_valid = np.all(np.isfinite(contour_xyz), axis=1)
    if occluded:
        contour_valid &= ~occluder[contour[:, 1], contour[:, 0]]
    partial = BoundaryResult(
        skeleton_points=skeleton_points,
        skeleton_pixels=skeleton_pixels,
        contour_points=int(contour.shape[0]),
        cloud_valid_fraction=valid_fraction,
        prior_points=int(prior_points.shape[0]),
    )
    metres_per_px = _metres_per_pixel(contour, contour_xyz, contour_valid, skeleton_points,
                                      skeleton_pixels)
    if metres_per_px is None:
        return replace(partial, error="no valid 3D points on the gallbladder contour")
    adjacent, hidden, on_bed = _adjacent_to_liver(
        contour, contour_xyz, contour_valid, attached_to, occluder if occluded else None,
        bed_mask if params.liver_bed_ends == "trim" and bool(bed_mask.any()) else None, cloud,
        metres_per_px, params,
    )
    n_adjacent = int(np.count_nonzero(adjacent))
    n_hidden = int(np.count_nonzero(hidden))
    partial = replace(partial, adjacent_points=n_adjacent, occluded_points=n_hidden)
    if n_adjacent == 0:
        return replace(
            partial,
            error=f"no gallbladder contour point within {params.adjacency_distance * 1e3:.1f} mm "
            "of liver or liver bed",
        )

    # 5. Side of the skeleton.
    centre_2d, axis_2d, right_2d = _skeleton_axis(skel_px, filled, x0, y0)
    offsets = (contour - centre_2d) @ right_2d
    merge_px = round(params.merge_gap / metres_per_px)
    # Occluded contour is unknown, not a gap: gaps are counted in visible contour points.
    visible_before = np.concatenate(([0], np.cumsum(~hidden)))
    runs = _contact_runs(adjacent, merge_px, params.min_run_points, visible_before)
    if not runs:
        return replace(
            partial, error="contact with liver is only in isolated points (noise), no run"
        )
    runs = _split_two_sided_runs(runs, offsets, params.two_sided_fraction)
    contact = {"right": 0, "left": 0}
    run_side: list[Literal["right", "left"]] = []
    for run in runs:
        side_of_run: Literal["right", "left"] = "right" if offsets[run].sum() >= 0 else "left"
        run_side.append(side_of_run)
        contact[side_of_run] += run.size
    notes: list[str] = []
    if skeleton_hidden:
        notes.append("the gallbladder's skeleton lies under instruments: no surface frame "
                     "and no grasp point")
    if n_hidden and n_hidden >= params.occlusion_note_fraction * contour.shape[0]:
        notes.append(
            f"{100.0 * n_hidden / contour.shape[0]:.0f} % of the gallbladder contour is occluded "
            "by instruments (counted as neither boundary nor free edge)"
        )
    # Contour points the prior supports (None: no prior, or it is ignored).
    supported = _supported(contour_xyz, contour_valid, prior_points, params.prior_radius)
    side_by_prior: str | None = None
    if params.side == "auto":
        side: Literal["right", "left"] = "right" if contact["right"] >= contact["left"] else "left"
        if supported is not None:
            support = {name: sum(int(supported[run].sum()) for run, s in zip(runs, run_side,
                                                                               strict=True)
                                 if s == name)
                       for name in ("right", "left")}
            best: Literal["right", "left"] = ("right" if support["right"] >= support["left"]
                                             else "left")
            if support[best] >= params.prior_min_points and best != side:
                side_by_prior = (
                    f"kept the {best} side, where the prior lies ({support[best]} vs "
                    f"{support[side]} contact points within {params.prior_radius * 1e3:.1f} mm "
                    f"of it), not the {side} side with more contact ({contact[side]} vs "
                    f"{contact[best]} px)")
                notes.append(side_by_prior)
                side = best
    else:
        side = params.side
    other = contact["left" if side == "right" else "right"]
    if contact[side] == 0:
        return replace(partial, error=f"no contact with liver on the {side} side")
    if other >= params.side_ambiguity_ratio * contact[side]:
        notes.append(
            f"contact on both sides of the skeleton ({contact[side]} vs {other} px); "
            f"kept the {side} side"
        )
    kept = np.sort(np.concatenate([r for r, s in zip(runs, run_side, strict=True) if s == side]))

    # 6. Clockwise order starting after the largest gap.
    kept = _start_after_largest_gap(kept, visible_before)
    kept = _between_end_corners(kept, contour, metres_per_px, params,
                                None if supported is None else supported[kept], axis_2d)
    kept, n_bed = _trim_bed_ends(kept, on_bed, contour, metres_per_px,
                                 params.min_attached_run)
    if kept.size == 0:
        return replace(
            partial, bed_trimmed_points=n_bed,
            error=("the gallbladder's contour lies only beside liver bed: no attachment left"
                   if not n_hidden else
                   f"the gallbladder's visible contour lies only beside liver bed ({n_hidden} "
                   "contour px hidden by instruments may hide attachments)"),
        )
    boundary_pixels = contour[kept]
    boundary_points = contour_xyz[kept]
    partial = replace(
        partial, boundary_points=boundary_points, boundary_pixels=boundary_pixels, side=side,
        bed_trimmed_points=n_bed,
        prior_support=0 if supported is None else int(supported[kept].sum()),
        side_by_prior=side_by_prior,
    )
    if boundary_points.shape[0] < params.min_boundary_points:
        notes.append(
            f"only {boundary_points.shape[0]} boundary points (< {params.min_boundary_points})"
        )

    # 8. Deviation from the principal line.
    deviation_mean, deviation_max = _line_deviation(boundary_points)

    # 7. Surface frame from the organ between skeleton and boundary.
    side_sign = 1.0 if side == "right" else -1.0
    along_b = (boundary_pixels - centre_2d) @ axis_2d
    sample_off = (sample_px - centre_2d) @ right_2d
    sample_along = (sample_px - centre_2d) @ axis_2d
    # Strictly between: a band next to the skeleton line is left out, because a skeleton axis a
    # pixel or two off would otherwise pull in the far side of the organ, which may lie
    # centimetres higher (a free edge lifted off the liver).
    inner = params.frame_inner_margin * float(np.max(side_sign * (boundary_pixels - centre_2d)
                                                     @ right_2d))
    between = (
        sample_valid
        & (side_sign * sample_off >= inner)
        & (sample_along >= along_b.min())
        & (sample_along <= along_b.max())
    )
    region = sample_xyz[between]
    frame: SurfaceFrame | None = None
    grasp: FloatArray | None = None
    # With the skeleton hidden (noted above) there is neither: the frame's origin and the
    # grasp line start on it.
    if skeleton_hidden:
        frame = None
    elif region.shape[0] < params.min_frame_points:
        notes.append(
            f"too few cloud points between skeleton and boundary for a frame "
            f"({region.shape[0]} < {params.min_frame_points})"
        )
    else:
        skeleton_centre = _path_midpoint(skeleton_points, skeleton_pixels)
        frame = _surface_frame(region, skeleton_centre, boundary_points, params.frame_axes)
        if frame is None:
            notes.append("surface points between skeleton and boundary are degenerate")
    if frame is not None:
        # 9. Grasp point, kept on the measured surface.
        from_skeleton, to_boundary = _grasp_line(
            boundary_points, boundary_pixels, skeleton_points, skeleton_centre,
            params.grasp_toward)
        target = from_skeleton + params.grasp_fraction * (to_boundary - from_skeleton)
        on_surface = region[np.argmin(np.linalg.norm(region - target, axis=1))]
        grasp = on_surface - params.grasp_offset * frame.normal

    quality = BoundaryQuality.DEGRADED if notes else BoundaryQuality.OK
    return replace(
        partial,
        surface_frame=frame,
        deviation_mean=deviation_mean,
        deviation_max=deviation_max,
        grasp_point=grasp,
        quality=quality,
        notes=tuple(notes),
    )


# --------------------------------------------------------------------------------------------
# Steps
# --------------------------------------------------------------------------------------------


def _downsample_factor(crop_shape: tuple[int, ...], params: BoundaryParams) -> int:
    longer, shorter = max(crop_shape[:2]), min(crop_shape[:2])
    by_size = math.ceil(longer / params.skeleton_max_side_px)
    by_width = shorter // params.skeleton_min_width_px
    return max(1, min(by_size, by_width))


def _main_skeleton_path(filled: npt.NDArray[np.uint8], factor: int, x0: int, y0: int) -> IntArray:
    """Full-resolution (u, v) pixels of the skeleton's main path, in path order."""
    if factor > 1:
        h, w = filled.shape
        ph, pw = -h % factor, -w % factor
        padded = np.pad(filled, ((0, ph), (0, pw))) * np.uint8(255)
        small_u8 = cv2.resize(
            padded, ((w + pw) // factor, (h + ph) // factor), interpolation=cv2.INTER_AREA
        )
        small = small_u8 >= 128
    else:
        small = filled > 0
    if not small.any():
        return np.zeros((0, 2), dtype=np.int64)
    skeleton = np.asarray(skeletonize(small, method="lee")) > 0  # type: ignore[no-untyped-call]
    rows, cols = np.nonzero(skeleton)
    if rows.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    order = _longest_path(rows, cols, skeleton.shape)
    # Centre of each low-resolution pixel, in full-resolution pixels.
    u = np.rint(x0 + cols[order] * factor + (factor - 1) / 2.0).astype(np.int64)
    v = np.rint(y0 + rows[order] * factor + (factor - 1) / 2.0).astype(np.int64)
    return np.stack((u, v), axis=1)


def _longest_path(rows: IntArray, cols: IntArray, shape: tuple[int, ...]) -> IntArray:
    """Node order of the longest geodesic path in the 8-connected pixel graph (double sweep).

    Plain Dijkstra on adjacency lists: a downsampled skeleton has a few hundred nodes, where
    scipy's sparse-graph set-up costs more than the search itself.
    """
    n = rows.size
    if n == 1:
        return np.zeros(1, dtype=np.int64)
    index = np.full((shape[0] + 2, shape[1] + 2), -1, dtype=np.int64)  # padded: no bounds checks
    index[rows + 1, cols + 1] = np.arange(n)
    neighbours: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
        nb = index[rows + 1 + dr, cols + 1 + dc]
        cost = math.sqrt(2.0) if dr and dc else 1.0
        for a, b in zip(np.nonzero(nb >= 0)[0].tolist(), nb[nb >= 0].tolist(), strict=True):
            neighbours[a].append((b, cost))
            neighbours[b].append((a, cost))
    # The largest connected piece: downsampling can cut a thin neck into two skeletons.
    component = np.full(n, -1, dtype=np.int64)
    sizes: list[int] = []
    for seed in range(n):
        if component[seed] >= 0:
            continue
        label, stack, size = len(sizes), [seed], 0
        component[seed] = label
        while stack:
            node = stack.pop()
            size += 1
            for nb_node, _ in neighbours[node]:
                if component[nb_node] < 0:
                    component[nb_node] = label
                    stack.append(nb_node)
        sizes.append(size)
    start = int(np.nonzero(component == int(np.argmax(sizes)))[0][0])
    a, _ = _farthest(neighbours, start)
    b, predecessor = _farthest(neighbours, a)
    path = [b]
    while path[-1] != a:
        path.append(predecessor[path[-1]])
    return np.asarray(path, dtype=np.int64)


def _farthest(neighbours: list[list[tuple[int, float]]], source: int) -> tuple[int, list[int]]:
    """Dijkstra from ``source``: the farthest reachable node and the predecessor list."""
    distance = [math.inf] * len(neighbours)
    predecessor = [-1] * len(neighbours)
    distance[source] = 0.0
    queue: list[tuple[float, int]] = [(0.0, source)]
    farthest, farthest_distance = source, 0.0
    while queue:
        d, node = heapq.heappop(queue)
        if d > distance[node]:
            continue
        if d > farthest_distance:
            farthest, farthest_distance = node, d
        for nb_node, cost in neighbours[node]:
            candidate = d + cost
            if candidate < distance[nb_node]:
                distance[nb_node] = candidate
                predecessor[nb_node] = node
                heapq.heappush(queue, (candidate, nb_node))
    return farthest, predecessor


def _strided_mask_pixels(filled: npt.NDArray[np.uint8], stride: int, x0: int, y0: int) -> IntArray:
    sub = filled[::stride, ::stride]
    rows, cols = np.nonzero(sub)
    return np.stack((x0 + cols * stride, y0 + rows * stride), axis=1).astype(np.int64)


def _ahead(values: _Array, k: int) -> _Array:
    """``values`` shifted circularly so that row i holds row i + k (a cheap ``np.roll(-k)``)."""
    k %= values.shape[0]
    return cast(_Array, np.concatenate((values[k:], values[:k]))) if k else values


def _signed_area(contour: IntArray) -> float:
    u, v = contour[:, 0].astype(np.float64), contour[:, 1].astype(np.float64)
    return 0.5 * float(np.sum(u * _ahead(v, 1) - _ahead(u, 1) * v))


def _metres_per_pixel(
    contour: IntArray,
    contour_xyz: FloatArray,
    contour_valid: BoolArray,
    skeleton_points: FloatArray,
    skeleton_pixels: IntArray,
) -> float | None:
    """Lateral scale at the organ, from the cloud itself (the extractor is not given K).

    A low quantile of 3D-step / pixel-step along the contour: steps along a slanted surface are
    longer than ``Z/f``, never shorter, so the low end is the fronto-parallel scale, which makes
    the ray length a safe upper bound of the pixels that 5 mm can span.
    """
    pair = contour_valid & _ahead(contour_valid, 1)
    if np.count_nonzero(pair) >= 3:
        step3 = np.linalg.norm(_ahead(contour_xyz, 1) - contour_xyz, axis=1)[pair]
        step2 = np.linalg.norm(_ahead(contour, 1) - contour, axis=1)[pair]
        ratio = step3[step2 > 0] / step2[step2 > 0]
        ratio = ratio[ratio > 0]
        if ratio.size:
            return float(np.quantile(ratio, 0.1))
    if skeleton_points.shape[0] >= 2:
        step3 = np.linalg.norm(np.diff(skeleton_points, axis=0), axis=1)
        step2 = np.linalg.norm(np.diff(skeleton_pixels, axis=0), axis=1)
        ok = (step2 > 0) & (step3 > 0)
        if ok.any():
            return float(np.quantile(step3[ok] / step2[ok], 0.1))
    return None


def _adjacent_to_liver(
    contour: IntArray,
    contour_xyz: FloatArray,
    contour_valid: BoolArray,
    attached_to: BoolArray,
    occluder: BoolArray | None,
    bed: BoolArray | None,
    cloud: npt.NDArray[np.floating],
    metres_per_px: float,
    params: BoundaryParams,
) -> tuple[BoolArray, BoolArray, BoolArray]:
    """Contour pixels whose outward rays reach liver/liver bed within the 3D distance.

    Third return value: adjacent pixels whose nearest hit is liver bed (all False when ``bed``
    is None, i.e. when bed is not told apart from liver).

    Also returns the contour pixels hidden by an instrument (``occluder``): those on or next
    to instrument pixels and those whose normal ray runs into an instrument before any liver
    (what lies behind it is unknown), unless a ray found liver within the distance anyway.
    A ray stops at the first liver *or instrument* pixel: crossing a thin shaft to the liver
    beyond it would turn a notch in the organ's outline into liver contact.
    """
    n = contour.shape[0]
    h, w = attached_to.shape
    k = min(params.tangent_half_window, max(1, (n - 1) // 2))
    tangent = (_ahead(contour, k) - _ahead(contour, -k)).astype(np.float64)
    norm = np.linalg.norm(tangent, axis=1)
    norm[norm == 0] = 1.0
    tangent /= norm[:, None]
    # Clockwise on screen (v down): the outward normal is the tangent turned by -90° on screen.
    normal = np.stack((tangent[:, 1], -tangent[:, 0]), axis=1)
    reach = int(min(params.max_ray_px, math.ceil(params.adjacency_distance / metres_per_px) + 1))
    # Cheap 2D pre-filter: contour pixels with no liver within `reach` pixels cannot pass, and on
    # a typical frame that is half of the contour (the free side).
    u0, v0 = contour.min(axis=0) - reach - 1
    u1, v1 = contour.max(axis=0) + reach + 2
    u0, v0, u1, v1 = max(0, int(u0)), max(0, int(v0)), min(w, int(u1)), min(h, int(v1))
    touching = np.zeros(n, dtype=bool)
    if occluder is not None:
        near_occluder = cv2.dilate(occluder.view(np.uint8), np.ones((3, 3), np.uint8))
        touching = near_occluder[contour[:, 1], contour[:, 0]] > 0
    window = np.ascontiguousarray(~attached_to[v0:v1, u0:u1]).view(np.uint8)
    if window.all():
        return np.zeros(n, dtype=bool), touching, np.zeros(n, dtype=bool)
    to_liver = cv2.distanceTransform(window, cv2.DIST_L2, cv2.DIST_MASK_3)
    near = to_liver[contour[:, 1] - v0, contour[:, 0] - u0] <= reach
    candidates = np.nonzero(contour_valid & near)[0]
    base = contour[candidates].astype(np.float64)
    origin_xyz = contour_xyz[candidates]
    nrm = normal[candidates]
    # 1: liver or liver bed, 2: instrument (a ray stops there, blocked), 3: liver bed when it
    # is told apart, 0: anything else.
    code: npt.NDArray[np.uint8] | None = None
    if occluder is not None or bed is not None:
        code = attached_to.view(np.uint8).copy()
        if occluder is not None:
            code |= np.left_shift(occluder.view(np.uint8), 1, dtype=np.uint8)
        if bed is not None:
            code[bed & attached_to] = _BED
    on_bed_candidates = np.zeros(candidates.size, dtype=bool)
    flat_mask = attached_to.reshape(-1) if code is None else code.reshape(-1)
    flat_cloud = cloud.reshape(-1, 3)
    best = np.full(candidates.size, np.inf)
    blocked_normal = np.zeros(candidates.size, dtype=bool)
    cone = math.radians(params.adjacency_cone_deg)
    angles = (0.0,) if cone == 0.0 else (0.0, -cone, cone)
    # Two passes: most attached points touch liver within a few pixels, so a short march settles
    # them and only the rays that found nothing are marched to the full reach. The side rays
    # are cast only for points the normal ray did not settle.
    short = min(reach, 8)
    for angle in angles:
        c, s = math.cos(angle), math.sin(angle)
        du = c * nrm[:, 0] - s * nrm[:, 1]
        dv = s * nrm[:, 0] + c * nrm[:, 1]
        pending = np.nonzero(best > params.adjacency_distance)[0]
        for steps in (np.arange(0, short + 1.0), np.arange(short + 1.0, reach + 1.0)):
            if pending.size == 0 or steps.size == 0:
                break
            found, blocked, found_bed = _nearest_hit_distance(
                base[pending], du[pending], dv[pending], origin_xyz[pending], steps,
                flat_mask, flat_cloud, w, h,
            )
            closer = found < best[pending]
            on_bed_candidates[pending[closer]] = found_bed[closer]
            best[pending] = np.minimum(best[pending], found)
            if angle == 0.0:
                blocked_normal[pending[blocked]] = True
            pending = pending[~np.isfinite(found) & ~blocked]
    adjacent = np.zeros(n, dtype=bool)
    adjacent[candidates] = best <= params.adjacency_distance
    hidden = touching.copy()
    hidden[candidates[blocked_normal]] = True
    hidden &= ~adjacent
    on_bed = np.zeros(n, dtype=bool)
    on_bed[candidates] = on_bed_candidates
    on_bed &= adjacent
    return adjacent, hidden, on_bed


def _nearest_hit_distance(
    base: FloatArray,
    du: FloatArray,
    dv: FloatArray,
    origin_xyz: FloatArray,
    steps: FloatArray,
    flat_mask: npt.NDArray[np.uint8] | BoolArray,
    flat_cloud: npt.NDArray[np.floating],
    w: int,
    h: int,
) -> tuple[FloatArray, BoolArray, BoolArray]:
    """3D distance from each ray's origin to the first liver pixels along it (inf: none).

    ``flat_mask``: bool (liver or not), or uint8 coding pixels 1 (liver), 2 (instrument),
    3 (liver bed) or 0; a ray whose first coded pixel is an instrument is *blocked*: distance
    inf, second return value True. Third: the first hit is liver bed.
    """
    u = np.rint(base[:, 0:1] + du[:, None] * steps).astype(np.intp)
    v = np.rint(base[:, 1:2] + dv[:, None] * steps).astype(np.intp)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    flat = np.where(inside, v * w + u, 0)
    rows = np.arange(base.shape[0])
    if flat_mask.dtype == np.bool_:
        hit = inside & flat_mask[flat]
        first = np.argmax(hit, axis=1)
        has_hit = hit[rows, first]
        blocked = np.zeros(base.shape[0], dtype=bool)
        first_bed = np.zeros(base.shape[0], dtype=bool)
    else:
        coded = np.where(inside, flat_mask[flat], 0)
        first = np.argmax(coded > 0, axis=1)
        first_code = coded[rows, first]
        blocked = first_code == 2
        first_bed = first_code == _BED
        has_hit = (first_code == 1) | first_bed
        hit = (coded == 1) | (coded == _BED)
    best = np.full(base.shape[0], np.inf)
    last = steps.size - 1
    # The first few liver pixels along the ray: the very first sits on a mask edge, where
    # stereo depth is least reliable (or NaN).
    for extra in range(3):
        j = np.minimum(first + extra, last)
        ok = has_hit & hit[rows, j]
        if not ok.any():
            continue
        idx = rows[ok]
        distance = np.linalg.norm(flat_cloud[flat[idx, j[ok]]] - origin_xyz[idx], axis=1)
        best[idx] = np.minimum(best[idx], np.where(np.isfinite(distance), distance, np.inf))
    return best, blocked, first_bed & np.isfinite(best)


def _skeleton_axis(
    skeleton_pixels: IntArray, filled: npt.NDArray[np.uint8], x0: int, y0: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Image centre, principal direction and "right" normal of the skeleton.

    A skeleton too short to have a direction (a round organ shrinks to a point) falls back to
    the second moments of the filled mask. "Right" is the normal with positive u (or positive v
    for a horizontal axis): the paper's right side for the usual view of the liver.
    """
    direction: FloatArray | None = None
    centre = skeleton_pixels.mean(axis=0).astype(np.float64)
    if skeleton_pixels.shape[0] >= 3:
        centred = skeleton_pixels - centre
        eigval, eigvec = np.linalg.eigh(centred.T @ centred)
        if eigval[1] > 1.0:  # an extent of more than about a pixel
            direction = eigvec[:, 1]
    if direction is None:
        moments = cv2.moments(filled, binaryImage=True)
        centre = np.array(
            [x0 + moments["m10"] / moments["m00"], y0 + moments["m01"] / moments["m00"]]
        )
        theta = 0.5 * math.atan2(2.0 * moments["mu11"], moments["mu20"] - moments["mu02"])
        direction = np.array([math.cos(theta), math.sin(theta)])
    right = np.array([-direction[1], direction[0]])
    if right[0] < -1e-9 or (abs(right[0]) <= 1e-9 and right[1] < 0):
        right = -right
    return centre, np.asarray(direction, dtype=np.float64), right


def _visible_between(indices: IntArray, visible_before: IntArray) -> IntArray:
    """Visible contour points strictly between each index and the next one, circularly.

    ``visible_before[i]`` = visible points among contour points ``0 .. i-1`` (length n + 1).
    """
    n = visible_before.size - 1
    nxt = _ahead(indices, 1)
    start = visible_before[np.minimum(indices + 1, n)]
    between = visible_before[nxt] - start
    wraps = nxt <= indices
    between[wraps] += visible_before[n]
    return np.asarray(between, dtype=np.int64)


def _contact_runs(
    adjacent: BoolArray, merge_px: int, min_points: int, visible_before: IntArray
) -> list[IntArray]:
    """Indices of adjacent contour points grouped into circular runs, small gaps bridged.

    A gap is measured in *visible* contour points, so a stretch hidden by an instrument does
    not split a run.
    """
    n = adjacent.size
    hits = np.nonzero(adjacent)[0]
    if hits.size == 0:
        return []
    if hits.size == n:
        return [hits]
    gaps = _visible_between(hits, visible_before)
    breaks = np.nonzero(gaps > merge_px)[0]
    if breaks.size == 0:
        return [hits] if hits.size >= min_points else []
    # A run starts after each break; rotate so that the first run starts at index 0.
    starts = (breaks + 1) % hits.size
    runs: list[IntArray] = []
    for a, b in zip(starts, _ahead(starts, 1), strict=True):
        run = np.concatenate((hits[a:], hits[:b])) if b <= a else hits[a:b]
        if run.size >= min_points:
            runs.append(run)
    return runs


def _split_two_sided_runs(
    runs: list[IntArray], offsets: FloatArray, fraction: float
) -> list[IntArray]:
    """Split runs that lie substantially on both sides of the skeleton axis into their sides."""
    out: list[IntArray] = []
    for run in runs:
        right = offsets[run] >= 0
        minority = min(int(right.sum()), int((~right).sum()))
        if minority < fraction * run.size:
            out.append(run)
            continue
        # Cut at every change of side along the run; pieces on one side are contiguous.
        cuts = np.nonzero(right[1:] != right[:-1])[0] + 1
        out.extend(piece for piece in np.split(run, cuts) if piece.size)
    return out


def _grasp_line(
    boundary: FloatArray,
    boundary_pixels: IntArray,
    skeleton: FloatArray,
    centre: FloatArray,
    rule: Literal["middle", "nearest"],
) -> tuple[FloatArray, FloatArray]:
    """The skeleton point and the boundary point the grasp point lies between (paper: "between
    the center of the skeleton and the boundary").

    ``nearest``: the skeleton's centre and the boundary point nearest it. That centre is the
    middle of the *visible* skeleton, and the forceps waiting at its home hides the fundus end
    of it: in the twin (seeds 4, 10) the visible skeleton ran from grid column 4 to 7-9 of 0-10,
    the grasp took a vertex two columns toward the neck, and the pull straightened the neck's
    half of the boundary while the fundus half stayed bowed at 1 mm. ``middle``: the middle of
    the *boundary* (the forceps does not cover the interface, which is the far side) and the
    skeleton point level with it along the boundary's principal line, so the pull acts across
    the middle of the bow.
    """
    if rule == "nearest":
        toward = boundary[np.argmin(np.linalg.norm(boundary - centre, axis=1))]
        return centre, np.asarray(toward, dtype=np.float64)
    mean = boundary.mean(axis=0)
    _, _, vt = np.linalg.svd(boundary - mean, full_matrices=False)
    t = (boundary - mean) @ vt[0]
    # Half-way along the principal line, not along the path: perspective stretches the near
    # end of the path in the image, and depth noise lengthens a 3D path where it is worst.
    t_mid = 0.5 * (float(t.min()) + float(t.max()))
    middle = boundary[np.argmin(np.abs(t - t_mid))]
    level = skeleton[np.argmin(np.abs((skeleton - mean) @ vt[0] - t_mid))]
    return np.asarray(level, dtype=np.float64), np.asarray(middle, dtype=np.float64)


def _trim_bed_ends(
    kept: IntArray, on_bed: BoolArray, contour: IntArray, metres_per_px: float, min_run: float
) -> tuple[IntArray, int]:
    """Drop the ends of the boundary that lie beside liver bed.

    Liver bed shows where the gallbladder has been dissected off: the stretch of its edge that
    lies beside bed at either end of the interface is a free edge, and counting it bends the
    boundary (twin seed 12: a 5 mm free stretch past the first attachment read 0.71 mm of
    deviation for 0.39 mm true) and sends rounds back over tissue already cut. The boundary runs
    from the first to the last stretch beside liver at least ``min_run`` long: a shorter one
    beyond the bed is the free edge wrapping the organ's tip past the bed, not attachment. Bed
    *between* such stretches stays: the interface runs on past it. Lengths are measured along
    the image contour (at the organ's scale), not in 3D: around a tip the free edge climbs off
    the liver, and its 3D length would pass a short stretch off as a long one.
    """
    if not on_bed[kept].any():
        return kept, 0
    liver = ~on_bed[kept]
    pixels = contour[kept].astype(np.float64)
    step = np.concatenate(([0.0], np.linalg.norm(np.diff(pixels, axis=0), axis=1))) * metres_per_px
    edges = np.diff(np.concatenate(([0], liver.view(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # [start, end)
    long_enough = [(a, b) for a, b in zip(starts, ends, strict=True)
                   if float(step[a + 1:b].sum()) >= min_run]
    if not long_enough:
        return kept[:0], int(kept.size)
    trimmed = kept[long_enough[0][0]: long_enough[-1][1]]
    return trimmed, int(kept.size - trimmed.size)


def _start_after_largest_gap(indices: IntArray, visible_before: IntArray) -> IntArray:
    """Sorted circular indices, rotated to start just after their largest circular gap.

    Gaps are counted in visible contour points: an occluded stretch is not where the
    interface ends.
    """
    if indices.size <= 1:
        return indices
    gaps = _visible_between(indices, visible_before)
    start = (int(np.argmax(gaps)) + 1) % indices.size
    return np.asarray(_ahead(indices, start), dtype=np.int64)


def _prior_points(prior: npt.ArrayLike | None) -> FloatArray | str:
    """The finite rows of a prior, (K, 3) (none for ``None``), or what is wrong with it."""
    try:
        points = as_boundary_prior(prior)
    except ValueError as exc:
        return str(exc)
    return np.asarray(points[np.all(np.isfinite(points), axis=1)], dtype=np.float64)


def _supported(contour_xyz: FloatArray, contour_valid: BoolArray, prior: FloatArray,
               radius: float) -> BoolArray | None:
    """Per contour point, whether a prior point lies within ``radius`` of it in 3D; ``None``
    without a prior (or with ``radius`` 0: the prior is ignored)."""
    if prior.shape[0] == 0 or radius <= 0.0:
        return None
    out = np.zeros(contour_xyz.shape[0], dtype=bool)
    if contour_valid.any():
        distance, _ = cKDTree(prior).query(contour_xyz[contour_valid], k=1,
                                           distance_upper_bound=radius)
        out[contour_valid] = np.isfinite(distance)
    return out


def _between_end_corners(
    kept: IntArray, contour: IntArray, metres_per_px: float, params: BoundaryParams,
    support: BoolArray | None = None, axis: FloatArray | None = None,
) -> IntArray:
    """The stretch of the ordered boundary between its corners (the interface's ends).

    Where a sac lies flat on the liver, the free contour beyond each end of the attachment is
    within the 3D distance of liver just like the attached edge, and the contact run goes on
    round the organ's end. The attached interface is a smooth curve and the organ's outline
    turns sharply where it ends (the end of the sac meets its attached side at a corner): the
    turning of the contour, measured between chords of ``end_corner_chord`` on each side, peaks
    there. The run is cut at every peak above ``end_corner_deg`` that has a full chord on both
    sides and more than 1.5 chords of run beyond it (a run that merely ends on a rounded tip
    has no such peak) — measured over ``end_corner_chord`` and again over
    ``end_corner_wide_chord``, for a corner rounded over bends that each turn less — and the
    longest piece (in the image) is kept — or, with ``support``
    (per point of ``kept``, whether the prior supports it), the piece with the most supported
    points, where one has at least ``prior_min_points``.

    With the skeleton's ``axis`` (image direction), the kept piece then takes in each
    neighbouring piece whose chord lies within ``end_piece_along_deg`` of the axis, and so on
    outward: round an end the outline runs *across* the organ, while a piece that runs along
    it is more of the attached side. Twin seed 110 (builtin masks, after the pull): the
    forceps folded the sac and its attached edge stepped 2 mm outward and bent by 50° over the
    20 mm span; the corner cut the interface in two there, the map held only the upper 24 mm,
    and with the lower 20 mm (three attachments) outside it the run was called separated at
    0.64. Both ends' pieces ran 80-90° off the axis.

    Only a *convex* peak is an end: the outline goes on round the organ there. Where the
    forceps' pull folds the sac, the attached edge has a notch — a concave turn followed,
    further on, by a convex one — and both passed the unsigned test (twin seed 30 with the
    builtin masks: an 8 mm outward step over 12 mm of edge, cut at either turn from Scene to
    Scene; with the hook hiding the lower half the upper piece won, the hook standing at the
    lower half's start read 15 mm from "the boundary", and 20 rounds in a row ended there).
    The span test measures the turning with its sign, so a concave turn within the span
    offsets the convex one, as a step turns and turns back.
    """
    if kept.size < 5 or params.end_corner_deg >= 180.0:
        return kept
    p = contour[kept].astype(np.float64)
    s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))))
    chord = params.end_corner_chord / metres_per_px
    if s[-1] < 3.0 * chord:
        return kept
    # Signed: positive where the path turns the way the contour goes round the organ (convex).
    orientation = math.copysign(1.0, _signed_area(contour))
    turning, sharp = _sharp_turns(p, s, chord, orientation, params.end_corner_deg)
    wide = params.end_corner_wide_chord / metres_per_px
    if params.end_corner_wide_chord > params.end_corner_chord and s[-1] >= 3.0 * wide:
        # Builtin seed 124 (tenth session): under the pull the sac's end met its attached
        # side at a corner rounded over two bends of 29 degrees 5 mm apart, each under the
        # threshold at 3 mm chords; the run went on along the free end, and the pull read
        # 3 mm of deviation where the twin's boundary had 0.5 mm, for 40 s and two grasps.
        wide_turning, wide_sharp = _sharp_turns(p, s, wide, orientation,
                                                params.end_corner_deg)
        turning = np.maximum(turning, np.where(wide_sharp, wide_turning, -np.inf))
        sharp |= wide_sharp
    if not sharp.any():
        return kept
    # One apex per stretch above the threshold: its largest turning.
    idx = np.nonzero(sharp)[0]
    groups = np.split(idx, np.nonzero(np.diff(idx) > 1)[0] + 1)
    apexes = [int(g[np.argmax(turning[g])]) for g in groups]
    if params.end_corner_span > 0.0:
        # An end turns away for good: the contour goes round the organ's end. A step in the
        # attached edge (twin seed 30: the pull folded the sac, and its edge kinks 4 mm out
        # and back down, turning 35-60 degrees twice) turns back within a few millimetres,
        # and cutting there kept one piece of the interface or the other from Scene to
        # Scene, so the round's start jumped 40 mm. Measured over the longer span, a step
        # barely turns.
        span = params.end_corner_span / metres_per_px
        apexes = [i for i in apexes
                  if _turning_deg(p, s, i, span, orientation) > params.end_corner_deg]
        if not apexes:
            return kept
    cuts = [0, *apexes, kept.size - 1]
    pieces = list(pairwise(cuts))
    chosen = max(range(len(pieces)), key=lambda k: s[pieces[k][1]] - s[pieces[k][0]])
    if support is not None:
        # The piece where the attachments not yet cut lie, even if it is the shorter one.
        best = max(range(len(pieces)),
                   key=lambda k: int(support[pieces[k][0]:pieces[k][1] + 1].sum()))
        if int(support[pieces[best][0]:pieces[best][1] + 1].sum()) >= params.prior_min_points:
            chosen = best
    first = last = chosen
    if axis is not None and params.end_piece_along_deg > 0.0:
        along = math.cos(math.radians(params.end_piece_along_deg))

        def runs_along(k: int) -> bool:
            chord = p[pieces[k][1]] - p[pieces[k][0]]
            length = float(np.linalg.norm(chord))
            return length > 0.0 and abs(float(chord @ axis)) >= along * length

        while first > 0 and runs_along(first - 1):
            first -= 1
        while last < len(pieces) - 1 and runs_along(last + 1):
            last += 1
    return kept[pieces[first][0] : pieces[last][1] + 1]


def _sharp_turns(p: FloatArray, s: FloatArray, chord: float, orientation: float,
                 threshold: float) -> tuple[FloatArray, BoolArray]:
    """The signed turning (degrees) of the path ``p`` (arc length ``s``) at every point between
    chords of ``chord`` each side (see :func:`_turning_deg`), and where it is a convex turn
    above ``threshold`` with more than 1.5 chords of path on both sides: a run ending on a
    rounded tip turns sharply within its last chord, and keeps it."""
    back = np.stack((np.interp(s - chord, s, p[:, 0]), np.interp(s - chord, s, p[:, 1])), 1)
    ahead = np.stack((np.interp(s + chord, s, p[:, 0]), np.interp(s + chord, s, p[:, 1])), 1)
    a, b = p - back, ahead - p
    norm = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    cosine = np.einsum("ij,ij->i", a, b) / np.maximum(norm, 1e-12)
    convex = orientation * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) > 0.0
    turning = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
    turning = np.where(convex, turning, -turning)
    margin = 1.5 * chord
    interior = (s >= margin) & (s <= s[-1] - margin) & (norm > 0)
    return turning, interior & (turning > threshold)


def _turning_deg(p: FloatArray, s: FloatArray, i: int, chord: float,
                 orientation: float) -> float:
    """The turning of the path ``p`` (arc length ``s``) at point ``i``, in degrees, between the
    chords to the points ``chord`` before and after it along the path, clipped to its ends;
    negative where it turns against ``orientation``, the sign of the contour's area
    (:func:`_signed_area`): there the outline is concave."""
    back = np.array([np.interp(s[i] - chord, s, p[:, 0]), np.interp(s[i] - chord, s, p[:, 1])])
    ahead = np.array([np.interp(s[i] + chord, s, p[:, 0]), np.interp(s[i] + chord, s, p[:, 1])])
    a, b = p[i] - back, ahead - p[i]
    norm = float(np.linalg.norm(a) * np.linalg.norm(b))
    if norm <= 0.0:
        return 0.0
    degrees = math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b) / norm))))
    return degrees if orientation * float(a[0] * b[1] - a[1] * b[0]) > 0.0 else -degrees


def _merge_occluded_pieces(
    contours: Any,
    largest: Any,
    gb_mask: BoolArray,
    occluder: BoolArray,
    params: BoundaryParams,
) -> Any:
    """Outer contour of the organ with the instruments over it counted as organ.

    An instrument crossing the gallbladder cuts its mask into pieces (the largest of which may
    be the wrong half) or notches its outline. Pieces connected to the largest one through an
    instrument (within ``occluder_merge_px``) are taken together, and the instrument pixels
    inside their convex hull are filled in: they hide organ, not background. The contour
    pixels on or next to the instrument are then flagged occluded by the adjacency step.
    """
    occ_u8 = occluder.view(np.uint8)
    k = params.occluder_merge_px
    touch = np.asarray(
        cv2.dilate(occ_u8, np.ones((2 * k + 1, 2 * k + 1), np.uint8)) if k else occ_u8,
        dtype=np.uint8,
    )
    if len(contours) > 1:
        _, labels = cv2.connectedComponents((gb_mask.view(np.uint8) | touch), connectivity=8)
        u, v = largest[0, 0]
        organ = labels[v, u]
        pieces = [c for c in contours if labels[c[0, 0, 1], c[0, 0, 0]] == organ]
    else:
        pieces = [largest]
    hull = cv2.convexHull(np.concatenate(pieces))
    x, y, w, h = cv2.boundingRect(hull)
    merged = np.zeros((h, w), dtype=np.uint8)
    cv2.fillConvexPoly(merged, hull - np.array([x, y], dtype=hull.dtype), 1)
    merged &= occ_u8[y : y + h, x : x + w]
    if not merged.any() and len(pieces) == 1:
        return largest
    cv2.drawContours(merged, pieces, -1, 1, thickness=cv2.FILLED, offset=(-x, -y))
    found, _ = cv2.findContours(merged, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=(x, y))
    if not found:
        return largest
    return max(found, key=lambda c: (cv2.contourArea(c), len(c)))


def _arc_weights(points: FloatArray) -> FloatArray:
    """Arc length each ordered point stands for; jumps over gaps are capped."""
    if points.shape[0] < 2:
        return np.ones(points.shape[0])
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    positive = seg[seg > 0]
    cap = 2.0 * float(np.median(positive)) if positive.size else 1.0
    seg = np.minimum(seg, cap)
    weights = np.zeros(points.shape[0])
    weights[:-1] += 0.5 * seg
    weights[1:] += 0.5 * seg
    if weights.sum() <= 0:
        return np.ones(points.shape[0])
    return weights


def _line_deviation(points: FloatArray) -> tuple[float | None, float | None]:
    if points.shape[0] < 2:
        return None, None
    weights = _arc_weights(points)
    centre = (weights[:, None] * points).sum(axis=0) / weights.sum()
    centred = points - centre
    cov = (weights[:, None] * centred).T @ centred / weights.sum()
    direction = np.linalg.eigh(cov)[1][:, 2]
    residual = centred - np.outer(centred @ direction, direction)
    distance = np.linalg.norm(residual, axis=1)
    return float((weights * distance).sum() / weights.sum()), float(distance.max())


def _path_midpoint(points: FloatArray, pixels: IntArray) -> FloatArray:
    """The point half-way along an ordered path, by its length in the image.

    Image length rather than 3D length: depth noise zig-zags a 3D path and lengthens it where
    the cloud is worst, which would drag the "centre" towards the noisiest end.
    """
    if points.shape[0] == 1:
        return np.asarray(points[0], dtype=np.float64)
    steps = np.linalg.norm(np.diff(pixels.astype(np.float64), axis=0), axis=1)
    cumulative = np.concatenate(([0.0], np.cumsum(steps)))
    half = 0.5 * cumulative[-1]
    i = int(np.clip(np.searchsorted(cumulative, half), 1, points.shape[0] - 1))
    span = cumulative[i] - cumulative[i - 1]
    t = 0.0 if span <= 0 else (half - cumulative[i - 1]) / span
    return np.asarray(points[i - 1] + t * (points[i] - points[i - 1]), dtype=np.float64)


def _pca(points: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Centroid, ascending eigenvalues and eigenvectors (columns) of the covariance."""
    origin = points.mean(axis=0)
    centred = points - origin
    eigval, eigvec = np.linalg.eigh(centred.T @ centred / points.shape[0])
    return origin, eigval, eigvec


def _surface_frame(
    region: FloatArray,
    skeleton_centre: FloatArray,
    boundary_points: FloatArray,
    axes: Literal["boundary", "pca"] = "boundary",
) -> SurfaceFrame | None:
    """Normal from the PCA of ``region``; in-plane axes from the boundary's line or the PCA.

    ``pca`` is the paper's rule: the region's in-plane principal axes, the secondary being the
    one closer to skeleton → boundary. ``boundary`` turns them so that the primary runs along
    the boundary's principal line (projected into the plane) and the secondary square to it:
    the FBF pulls along -secondary, and only a pull square to the boundary straightens it. The
    region between a pear-shaped sac's skeleton and its boundary is a wedge whose axis is 10°
    off the boundary's (twin seed 10); at 10° a pull that reached 0.54 mm square to the line
    bent it back to 0.93 mm after 20 mm (a shear along it).
    """
    origin, eigval, eigvec = _pca(region)
    # One trimming pass: points far off the fitted plane (an instrument over the organ, a
    # stereo outlier) are dropped and the plane refitted.
    residual = np.abs((region - origin) @ eigvec[:, 0])
    scale = max(3.0 * 1.4826 * float(np.median(residual)), 5e-4)
    inliers = region[residual <= scale]
    if inliers.shape[0] >= 4 and inliers.shape[0] < region.shape[0]:
        origin, eigval, eigvec = _pca(inliers)
    if eigval[1] <= 1e-12:  # a line or a point, not a surface
        return None
    normal = eigvec[:, 0]
    if normal @ (-origin) < 0:  # towards the camera, which sits at the origin of ecm_left
        normal = -normal
    towards_boundary = boundary_points.mean(axis=0) - skeleton_centre
    in_plane = (eigvec[:, 2], eigvec[:, 1])
    # The paper realigns the axes so that the secondary one runs skeleton -> boundary.
    secondary = max(in_plane, key=lambda axis: abs(float(axis @ towards_boundary)))
    if secondary @ towards_boundary < 0:
        secondary = -secondary
    if axes == "boundary" and boundary_points.shape[0] >= 2:
        _, _, line = _pca(boundary_points)
        along = line[:, 2] - (line[:, 2] @ normal) * normal
        if float(np.linalg.norm(along)) > 1e-9:
            along /= np.linalg.norm(along)
            square = np.cross(normal, along)
            secondary = square if square @ towards_boundary >= 0 else -square
    secondary = secondary - (secondary @ normal) * normal
    secondary /= np.linalg.norm(secondary)
    primary = np.cross(secondary, normal)
    return SurfaceFrame(origin=origin, axes=np.stack((primary, secondary, normal), axis=1))
