"""The contract between perception and everything above it.

Perception is the bottom floor of the dependency graph (DESIGN §2): it imports nothing of ours.
It owns two things the rest of the system is written against:

* the camera side: :class:`StereoFrame`, :class:`StereoCalibration` and the
  :class:`StereoCamera` protocol, which the digital twin and the ROS 2 bridge implement;
* the output side: :class:`Scene`, the one immutable, timestamped snapshot that perception hands
  to the executive. Skills and guards read a Scene; they never call a model.

Everything is SI (metres, seconds, radians) and expressed in the left rectified camera frame,
``ecm_left`` (OpenCV optical convention: x right, y down, z forward).

A Scene never passes a guess off as a measurement: every optional result is ``None`` (or an
empty array) when it was not measured, and :attr:`Scene.errors` says why.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
UInt8Array = npt.NDArray[np.uint8]

CAMERA_FRAME = "ecm_left"


class TissueClass(str, enum.Enum):
    """Tissue classes segmented by perception (the paper's dataset, with liver bed)."""

    LIVER = "liver"
    GALLBLADDER = "gallbladder"
    LIVER_BED = "liver_bed"


class Instrument(str, enum.Enum):
    """Instruments with keypoint definitions, as in the authors' published dataset."""

    FBF = "fbf"  # Fenestrated Bipolar Forceps
    PCH = "pch"  # Permanent Cautery Hook


#: Keypoint names per instrument, in dataset order.
KEYPOINTS: Mapping[Instrument, tuple[str, ...]] = MappingProxyType(
    {
        Instrument.FBF: ("Head", "Edge", "Center", "TipLeft", "TipRight"),
        Instrument.PCH: (
            "LeftScrewBottom",
            "LeftScrewTop",
            "CentralScrew",
            "StartHook",
            "CentralHook",
            "TipHook",
            "RightScrewTop",
            "RightScrewBottom",
        ),
    }
)

#: The keypoint that anchors each instrument's tip estimate (DESIGN §4).
TIP_ANCHOR: Mapping[Instrument, str] = MappingProxyType(
    {Instrument.FBF: "Center", Instrument.PCH: "CentralScrew"}
)

#: Label values of a per-pixel label map (simulator ground truth and dataset export).
LABELS: Mapping[str, int] = MappingProxyType(
    {"background": 0, "liver": 1, "gallbladder": 2, "liver_bed": 3, "fbf": 4, "pch": 5}
)


def _frozen(array: npt.ArrayLike | None, dtype: npt.DTypeLike | None = None) -> np.ndarray | None:
    """Return a read-only copy-free view so a Scene's arrays cannot be mutated after the fact."""
    if array is None:
        return None
    out = np.asarray(array, dtype=dtype)
    if out.flags.writeable:
        out = out.view()
        out.flags.writeable = False
    return out


# --------------------------------------------------------------------------------------------
# Camera side
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StereoCalibration:
    """Stereo calibration in OpenCV's convention (``stereoCalibrate``/``stereoRectify``).

    Attributes:
        image_size: (width, height) in pixels.
        K_left, K_right: 3×3 intrinsic matrices.
        D_left, D_right: distortion coefficients (OpenCV order).
        R, T: rotation (3×3) and translation (3, metres) from the left to the right camera.
    """

    image_size: tuple[int, int]
    K_left: FloatArray
    D_left: FloatArray
    K_right: FloatArray
    D_right: FloatArray
    R: FloatArray
    T: FloatArray

    def __post_init__(self) -> None:
        for name in ("K_left", "D_left", "K_right", "D_right", "R", "T"):
            object.__setattr__(self, name, _frozen(getattr(self, name), np.float64))
        if self.K_left.shape != (3, 3) or self.K_right.shape != (3, 3):
            raise ValueError("K_left and K_right must be 3x3")
        if self.R.shape != (3, 3) or self.T.reshape(-1).shape != (3,):
            raise ValueError("R must be 3x3 and T must have 3 elements")

    @property
    def baseline(self) -> float:
        """Distance between the two optical centres, metres."""
        return float(np.linalg.norm(self.T))


@dataclass(frozen=True)
class StereoFrame:
    """One synchronised stereo capture.

    Attributes:
        left, right: H×W×3 uint8 RGB images (unrectified, as the camera delivers them).
        stamp: capture time on the system clock, seconds.
        sequence: monotonically increasing frame counter of the camera.
        depth: optional H×W metric depth (z, metres) in the left camera, NaN where unknown;
            only backends that have it (the simulator) fill it, for tests that ask for it.
        labels: optional H×W uint8 label map (values of :data:`LABELS`), simulator only.
        keypoints: optional ground-truth keypoints in the left image, per instrument value, as
            (K, 2) pixel coordinates in :data:`KEYPOINTS` order, NaN where not visible;
            simulator only (the oracle keypoint backend and dataset export read it).
    """

    left: UInt8Array
    right: UInt8Array
    stamp: float
    sequence: int
    depth: FloatArray | None = None
    labels: UInt8Array | None = None
    keypoints: Mapping[str, FloatArray] | None = None

    def __post_init__(self) -> None:
        if self.keypoints is not None:
            object.__setattr__(
                self,
                "keypoints",
                MappingProxyType({k: _frozen(v, np.float64) for k, v in self.keypoints.items()}),
            )
        object.__setattr__(self, "left", _frozen(self.left))
        object.__setattr__(self, "right", _frozen(self.right))
        object.__setattr__(self, "depth", _frozen(self.depth))
        object.__setattr__(self, "labels", _frozen(self.labels))
        if self.left.shape != self.right.shape:
            raise ValueError(f"left {self.left.shape} and right {self.right.shape} differ")


@runtime_checkable
class StereoCamera(Protocol):
    """What perception consumes: the twin's endoscope and the ROS 2 bridge implement it."""

    @property
    def calibration(self) -> StereoCalibration:
        """The calibration a real stereo calibration would give for this camera."""
        ...

    def capture(self) -> StereoFrame:
        """Return the newest frame. Never blocks for longer than one frame period."""
        ...


# --------------------------------------------------------------------------------------------
# Output side
# --------------------------------------------------------------------------------------------


class TrackState(str, enum.Enum):
    """Life cycle of a keypoint track."""

    TENTATIVE = "tentative"
    CONFIRMED = "confirmed"
    COASTING = "coasting"
    LOST = "lost"


@dataclass(frozen=True)
class KeypointTrack:
    """A Kalman-filtered 3D keypoint (constant-velocity model)."""

    name: str
    position: FloatArray  # (3,) metres, camera frame
    velocity: FloatArray  # (3,) m/s
    covariance: FloatArray  # (3, 3) position covariance, m²
    state: TrackState
    missed_frames: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _frozen(self.position, np.float64))
        object.__setattr__(self, "velocity", _frozen(self.velocity, np.float64))
        object.__setattr__(self, "covariance", _frozen(self.covariance, np.float64))


@dataclass(frozen=True)
class InstrumentEstimate:
    """Vision's estimate of one instrument: its keypoint tracks and tip."""

    instrument: Instrument
    tracks: Mapping[str, KeypointTrack]
    tip: FloatArray | None  # (3,) metres, camera frame; None when the anchor track is lost
    tip_state: TrackState

    def __post_init__(self) -> None:
        object.__setattr__(self, "tracks", MappingProxyType(dict(self.tracks)))
        object.__setattr__(self, "tip", _frozen(self.tip, np.float64))


@dataclass(frozen=True)
class SurfaceFrame:
    """Local frame on the gallbladder surface, from PCA (DESIGN §9).

    ``axes`` holds unit column vectors: primary (along the boundary), secondary (from skeleton
    towards the boundary) and normal (towards the camera), forming a right-handed basis.
    """

    origin: FloatArray  # (3,)
    axes: FloatArray  # (3, 3) columns: primary, secondary, normal

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin", _frozen(self.origin, np.float64))
        object.__setattr__(self, "axes", _frozen(self.axes, np.float64))
        if self.origin.shape != (3,) or self.axes.shape != (3, 3):
            raise ValueError("SurfaceFrame needs origin (3,) and axes (3, 3)")

    @property
    def primary(self) -> FloatArray:
        return self.axes[:, 0]

    @property
    def secondary(self) -> FloatArray:
        return self.axes[:, 1]

    @property
    def normal(self) -> FloatArray:
        return self.axes[:, 2]


@dataclass(frozen=True)
class SceneQuality:
    """How much a Scene can be trusted; guards read these, never assume them."""

    boundary_points: int = 0
    skeleton_points: int = 0
    cloud_valid_fraction: float = 0.0
    mask_confidence: Mapping[str, float] = field(default_factory=dict)
    #: of the boundary points, how many were carried from earlier frames because an instrument
    #: hides them now (:mod:`perception.boundary_memory`); ``boundary_points`` counts measured ones
    carried_boundary_points: int = 0
    #: fraction of the gallbladder's contour hidden by instruments: a boundary missing from a
    #: Scene with much of it hidden may be hidden, not gone
    occluded_contour_fraction: float = 0.0
    #: points of the boundary prior the extractor was given (:class:`BoundaryPriorSink`; 0:
    #: none), and how many of the boundary's points it supported: a boundary chosen by the
    #: prior says so here and in the Scene's errors
    boundary_prior_points: int = 0
    boundary_prior_support: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mask_confidence", MappingProxyType(dict(self.mask_confidence)))


def _no_points() -> FloatArray:
    points = np.zeros((0, 3))
    points.flags.writeable = False
    return points


@dataclass(frozen=True)
class Scene:
    """One immutable perception snapshot.

    Attributes:
        stamp: capture time of the frame it was computed from (system clock, seconds).
        completed: time the pipeline finished with it; ``completed - stamp`` is its latency.
        sequence: the source frame's sequence number.
        masks: per-class boolean masks (keys: :class:`TissueClass` values).
        cloud: organised H×W×3 point cloud in metres, NaN where invalid; may be ``None``.
        skeleton_points: (N, 3) 3D skeleton of the gallbladder.
        boundary_points: (M, 3) gallbladder/liver boundary, ordered clockwise from the centre.
        surface_frame: local surface frame, or ``None`` when it could not be computed.
        boundary_deviation: mean distance of boundary points from their PCA line, metres.
        boundary_deviation_max: the largest such distance, metres.
        grasp_point: (3,) grasp target, or ``None``.
        instruments: vision estimates keyed by :class:`Instrument` value.
        quality: point counts and confidences.
        errors: why something is missing; empty when every result was measured.
        projection: 3×4 projection of the camera whose frame every 3D field is in (the
            rectified left camera), so a point can be looked up in the masks; ``None`` when
            the source did not say (scripted Scenes).
        instrument_mask: pixels the instruments cover (any tool), on the masks' grid; ``None``
            when the segmentation gave none.
    """

    stamp: float
    completed: float
    sequence: int = -1
    masks: Mapping[str, BoolArray] = field(default_factory=dict)
    cloud: FloatArray | None = None
    skeleton_points: FloatArray = field(default_factory=_no_points)
    boundary_points: FloatArray = field(default_factory=_no_points)
    surface_frame: SurfaceFrame | None = None
    boundary_deviation: float | None = None
    boundary_deviation_max: float | None = None
    grasp_point: FloatArray | None = None
    instruments: Mapping[str, InstrumentEstimate] = field(default_factory=dict)
    quality: SceneQuality = field(default_factory=SceneQuality)
    errors: tuple[str, ...] = ()
    projection: FloatArray | None = None
    instrument_mask: BoolArray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "masks", MappingProxyType({k: _frozen(v, bool) for k, v in self.masks.items()})
        )
        object.__setattr__(self, "projection", _frozen(self.projection, np.float64))
        object.__setattr__(self, "instrument_mask", _frozen(self.instrument_mask, bool))
        if self.projection is not None and self.projection.shape != (3, 4):
            raise ValueError(f"projection must be 3×4, got {self.projection.shape}")
        object.__setattr__(self, "cloud", _frozen(self.cloud, np.float64))
        object.__setattr__(self, "skeleton_points", _frozen(self.skeleton_points, np.float64))
        object.__setattr__(self, "boundary_points", _frozen(self.boundary_points, np.float64))
        object.__setattr__(self, "grasp_point", _frozen(self.grasp_point, np.float64))
        object.__setattr__(self, "instruments", MappingProxyType(dict(self.instruments)))
        object.__setattr__(self, "errors", tuple(self.errors))
        for name in ("skeleton_points", "boundary_points"):
            points = getattr(self, name)
            if points.ndim != 2 or points.shape[1] != 3:
                raise ValueError(f"{name} must have shape (N, 3), got {points.shape}")

    @classmethod
    def empty(cls, stamp: float, completed: float, *errors: str, sequence: int = -1) -> Scene:
        """A Scene that measured nothing, saying why."""
        return cls(stamp=stamp, completed=completed, sequence=sequence, errors=errors)

    @property
    def has_boundary(self) -> bool:
        return bool(self.boundary_points.shape[0] > 0)

    def age(self, now: float) -> float:
        """Seconds since the source frame was captured."""
        return now - self.stamp

    def project(self, points: npt.ArrayLike) -> FloatArray | None:
        """Pixel coordinates (u, v) of camera-frame ``points`` (N, 3), NaN for a point behind
        the camera; ``None`` when the Scene has no :attr:`projection`."""
        if self.projection is None:
            return None
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        homogeneous = np.hstack([p, np.ones((p.shape[0], 1))]) @ self.projection.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = homogeneous[:, :2] / homogeneous[:, 2:3]
        uv[~(homogeneous[:, 2] > 0)] = np.nan
        out: FloatArray = uv
        return out

    def tip(self, instrument: Instrument | str) -> FloatArray | None:
        """The tracked tip of ``instrument`` or ``None`` when it is not tracked."""
        estimate = self.instruments.get(Instrument(instrument).value)
        return None if estimate is None else estimate.tip


@runtime_checkable
class SceneSource(Protocol):
    """Anything that offers the latest Scene (the perception service, a scripted fake)."""

    def latest(self) -> Scene | None:
        """The newest complete Scene, or ``None`` before the first one."""
        ...


def as_boundary_prior(points: npt.ArrayLike | None) -> FloatArray:
    """A boundary prior as a read-only (K, 3) float array (``None``: none); ``ValueError``
    naming the shape otherwise. What every :class:`BoundaryPriorSink` checks."""
    try:
        prior = np.zeros((0, 3)) if points is None else np.array(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"boundary prior is not an array of numbers: {exc}") from exc
    if prior.ndim != 2 or prior.shape[1] != 3:
        raise ValueError(f"boundary prior must have shape (K, 3), got {prior.shape}")
    prior.flags.writeable = False
    return prior


@runtime_checkable
class BoundaryPriorSink(Protocol):
    """A Scene source that takes advice on where the boundary is attached.

    The executive knows what a single frame cannot: where the boundary was attached before any
    energy and where energy has been since (``skills.dissection_map``). The boundary extractor
    uses such points to choose between the stretches of contact a frame shows
    (:func:`perception.boundary.extract_boundary`, ``prior``). Sources that do not implement
    this protocol (perception in another process, for now) simply go without;
    ``executive.testing.ScriptedPerception`` records the advice.
    """

    def set_boundary_prior(self, points: npt.ArrayLike | None) -> None:
        """(K, 3) points in the Scene's camera frame, metres, for the next frames; ``None``
        or an empty array: none."""
        ...
