"""The perception service: stereo frames in, immutable :class:`~perception.scene.Scene` out.

Two parts (DESIGN §3, §9):

* :class:`PerceptionPipeline` turns one :class:`~perception.scene.StereoFrame` into one Scene:
  point cloud (SGBM on the rectified pair, or the frame's rendered depth), tissue masks
  (a :class:`~perception.segmentation.SegmentationBackend`), boundary, skeleton, surface frame,
  deviation and grasp point (:func:`~perception.boundary.extract_boundary`), and instrument
  keypoints (a :class:`~perception.keypoints.KeypointBackend` → window-median lifting over the
  organised cloud → one :class:`~perception.tracking.InstrumentTracker` per instrument).
* :class:`PerceptionService` runs the pipeline on a camera and offers the newest Scene through
  ``latest()`` (the :class:`~perception.scene.SceneSource` protocol), either from a background
  thread (``mode="thread"``, for hardware) or in lock step with an injected clock
  (``mode="lockstep"``, for the digital twin: a new frame is captured and processed inside
  ``latest()`` whenever one is due, so runs are deterministic).

Frames. The cloud lives in ``ecm_left``, the left *rectified* camera, on the rectified pixel
grid; masks and keypoints come from the unrectified left image. Both are brought onto the
rectified grid: masks by ``cv2.remap`` with the left rectification map (nearest neighbour, so a
mask stays a mask), keypoints by ``cv2.undistortPoints(K, D, R1, P1)``, and the rendered-depth
cloud by rotating its points with ``R1`` and remapping the organised grid. When the calibration
makes rectification the identity (zero distortion, ``R1 = I``, ``P1 = K`` — the twin's exact
camera, checked to 1e-12 on the matrices, not assumed) these steps are skipped: they would
return their input. So every grid in a Scene (masks, cloud) is the rectified left grid.

Failure. Nothing inside a backend reaches the caller as an exception: a backend that raises, or
answers with an error, leaves its part of the Scene empty (``None``, empty arrays) and adds a
line to :attr:`Scene.errors`; everything else is still measured. A frame older than
``max_frame_age`` when processing starts is processed (its stamp says how old the result is)
and flagged in ``errors``. Nothing is ever carried over from a previous frame except the Kalman
tracks, whose states say how they were obtained (CONFIRMED, COASTING, …).

Backends are chosen by ``type`` in :class:`PerceptionConfig` and looked up in a small table of
``"module:attribute"`` entries (:data:`SEGMENTATION_BACKENDS`, :data:`KEYPOINT_BACKENDS`), so
choosing ``oracle`` never imports torch. An entry is either a callable taking the options
mapping, or a class with a ``from_options(options)`` class method.
"""

from __future__ import annotations

import difflib
import importlib
import math
import re
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Annotated, Any, ClassVar, Literal, Protocol, cast

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator

from perception.boundary import BoundaryParams, BoundaryQuality, BoundaryResult, extract_boundary
from perception.boundary_memory import BoundaryMemory, BoundaryMemoryParams
from perception.keypoints import KeypointBackend, KeypointDetections, OracleKeypointNoise
from perception.lifting import LiftingParams, lift_points
from perception.scene import (
    TIP_ANCHOR,
    BoolArray,
    FloatArray,
    Instrument,
    InstrumentEstimate,
    Scene,
    SceneQuality,
    StereoCalibration,
    StereoCamera,
    StereoFrame,
    TissueClass,
    as_boundary_prior,
)
from perception.segmentation import (
    OracleNoise,
    OracleSegmentation,
    SegmentationBackend,
    SegmentationResult,
)
from perception.stereo import (
    RectificationMaps,
    StereoMatcher,
    StereoParams,
    cloud_from_depth,
    rectification_maps,
)
from perception.tracking import InstrumentTracker, TrackingParams
from perception.yolo_onnx import YoloOnnxKeypointsOptions, YoloOnnxSegmentationOptions

__all__ = [
    "KEYPOINT_BACKENDS",
    "SEGMENTATION_BACKENDS",
    "FrameReport",
    "KeypointConfig",
    "PerceptionClock",
    "PerceptionConfig",
    "PerceptionPipeline",
    "PerceptionService",
    "SegmentationConfig",
    "ServiceStats",
    "build_service",
    "oracle_segmentation",
]


# --------------------------------------------------------------------------------------------
# Quantities: perception may not import the executive's unit types, so a tiny parser here.
# --------------------------------------------------------------------------------------------

_FACTORS: Mapping[str, Mapping[str, float]] = MappingProxyType(
    {
        "length": {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6},
        "duration": {"s": 1.0, "ms": 1e-3},
    }
)
_QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([a-z]*)\s*$")


def _quantity(dimension: str) -> Callable[[Any], float]:
    units = _FACTORS[dimension]

    def parse(value: Any) -> float:
        if isinstance(value, bool):
            raise ValueError(f"expected a {dimension}, got a boolean")
        if isinstance(value, int | float):
            number = float(value)
        elif isinstance(value, str) and (match := _QUANTITY.match(value)):
            unit = match.group(2) or next(iter(units))
            if unit not in units:
                raise ValueError(
                    f"{value!r}: unit {unit!r} is not a {dimension}; use one of "
                    f"{', '.join(units)} or a bare number in {next(iter(units))}"
                )
            number = float(match.group(1)) * units[unit]
        else:
            raise ValueError(f"expected a {dimension} such as 0.1 or '100 {list(units)[-1]}', "
                             f"got {value!r}")
        if not math.isfinite(number):
            raise ValueError(f"{value!r} is not finite")
        return number

    return parse


Length = Annotated[float, BeforeValidator(_quantity("length"))]
Duration = Annotated[float, BeforeValidator(_quantity("duration"))]


# --------------------------------------------------------------------------------------------
# Backend table and config
# --------------------------------------------------------------------------------------------

#: Segmentation backends by ``type``: ``"module:attribute"``, imported only when chosen.
SEGMENTATION_BACKENDS: Mapping[str, str] = MappingProxyType(
    {
        "oracle": "perception.service:oracle_segmentation",
        "builtin": "perception.segmentation:BuiltinSegmentation",
        "yolo-onnx": "perception.yolo_onnx:YoloOnnxSegmentation",
    }
)

#: Keypoint backends by ``type``.
KEYPOINT_BACKENDS: Mapping[str, str] = MappingProxyType(
    {
        "oracle": "perception.keypoints:OracleKeypoints",
        "builtin": "perception.keypoints_builtin:BuiltinKeypoints",
        "yolo-onnx": "perception.yolo_onnx:YoloOnnxKeypoints",
    }
)


def oracle_segmentation(options: Mapping[str, Any]) -> OracleSegmentation:
    """The table entry of ``oracle``: ``options`` are :class:`OracleNoise` fields."""
    return OracleSegmentation(OracleNoise.model_validate(dict(options)))


def _unknown(kind: str, name: str, known: Mapping[str, str]) -> str:
    close = difflib.get_close_matches(name, list(known), n=3)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    return f"unknown {kind} backend {name!r}{hint} (known: {', '.join(sorted(known))})"


def _load_backend(kind: str, table: Mapping[str, str], name: str,
                  options: Mapping[str, Any]) -> Any:
    if name not in table:
        raise ValueError(_unknown(kind, name, table))
    module_name, _, attribute = table[name].partition(":")
    target: Any = importlib.import_module(module_name)
    for part in attribute.split("."):
        target = getattr(target, part)
    factory = getattr(target, "from_options", target)
    return factory(dict(options))


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _BackendConfig(_Model):
    _kind: ClassVar[str]
    _table: ClassVar[Mapping[str, str]]
    #: options models checked when the config is validated (no import of the backend needed)
    _option_models: ClassVar[Mapping[str, type[BaseModel]]]

    type: str = "oracle"
    options: dict[str, Any] = Field(default_factory=dict)

    @field_validator("type")
    @classmethod
    def _known(cls, value: str) -> str:
        if value not in cls._table:
            raise ValueError(_unknown(cls._kind, value, cls._table))
        return value

    def model_post_init(self, context: Any) -> None:
        model = self._option_models.get(self.type)
        if model is not None:
            model.model_validate(self.options)


class SegmentationConfig(_BackendConfig):
    """``type``: a key of :data:`SEGMENTATION_BACKENDS`; ``options``: the backend's own."""

    _kind = "segmentation"
    _table = SEGMENTATION_BACKENDS
    _option_models = MappingProxyType(
        {"oracle": OracleNoise, "yolo-onnx": YoloOnnxSegmentationOptions}
    )

    def build(self) -> SegmentationBackend:
        backend = _load_backend(self._kind, self._table, self.type, self.options)
        return cast(SegmentationBackend, backend)


class KeypointConfig(_BackendConfig):
    """``type``: a key of :data:`KEYPOINT_BACKENDS`; ``options``: the backend's own."""

    _kind = "keypoint"
    _table = KEYPOINT_BACKENDS
    _option_models = MappingProxyType(
        {"oracle": OracleKeypointNoise, "yolo-onnx": YoloOnnxKeypointsOptions}
    )

    def build(self) -> KeypointBackend:
        backend = _load_backend(self._kind, self._table, self.type, self.options)
        return cast(KeypointBackend, backend)


#: Where each instrument's tracked anchor (:data:`TIP_ANCHOR`) sits in its tool frame (the
#: frame ``measured_cp`` reports), metres. FBF: ``Center`` is the tool origin. PCH:
#: ``CentralScrew`` is on the clevis, 2.6 mm off the axis and 6 mm behind the hook's bend (the
#: tool origin and electrode) — 6.5 mm in all. These are the twin's instrument geometry
#: (``sim/instruments.py``, checked equal by a test); calibrate them for a real instrument.
DEFAULT_ANCHOR_OFFSETS: Mapping[str, tuple[float, float, float]] = MappingProxyType(
    {"fbf": (0.0, 0.0, 0.0), "pch": (0.0, -0.0026, -0.006)}
)


class PerceptionConfig(_Model):
    """Everything the pipeline and the service need; SI numbers or ``"3 mm"``/``"100 ms"``.

    ``keypoints: null`` runs without instrument tracking.
    """

    cloud: Literal["stereo", "depth"] = Field(
        "stereo", description="SGBM on the rectified pair, or the frame's rendered depth (twin)"
    )
    stereo: StereoParams = StereoParams()
    segmentation: SegmentationConfig = SegmentationConfig()
    keypoints: KeypointConfig | None = KeypointConfig()
    boundary: BoundaryParams = BoundaryParams()
    lifting: LiftingParams = LiftingParams()
    tracking: TrackingParams = TrackingParams()
    boundary_memory: BoundaryMemoryParams = BoundaryMemoryParams()
    mode: Literal["thread", "lockstep"] = "thread"
    period: Duration = Field(0.1, ge=0.0, description="time between captures, seconds")
    max_frame_age: Duration = Field(
        0.3, gt=0.0, description="a frame older than this when processed is flagged (§8.2)"
    )
    anchor_offsets: dict[str, tuple[Length, Length, Length]] = Field(
        default_factory=lambda: dict(DEFAULT_ANCHOR_OFFSETS),
        description="per instrument, the tracked anchor's position in the tool frame, metres",
    )

    @field_validator("anchor_offsets")
    @classmethod
    def _instruments(
        cls, value: dict[str, tuple[float, float, float]]
    ) -> dict[str, tuple[float, float, float]]:
        known = {i.value for i in Instrument}
        unknown = sorted(set(value) - known)
        if unknown:
            raise ValueError(f"anchor_offsets: unknown instrument(s) {', '.join(unknown)} "
                             f"(known: {', '.join(sorted(known))})")
        return {**DEFAULT_ANCHOR_OFFSETS, **value}

    def anchor_offset(self, instrument: Instrument | str) -> FloatArray:
        """(3,) tool-frame position of ``instrument``'s tracked anchor, metres."""
        return np.array(self.anchor_offsets[Instrument(instrument).value], dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Rectification of the left image's products
# --------------------------------------------------------------------------------------------


class _LeftRectifier:
    """Brings masks, pixels and a left-camera cloud onto the rectified left grid."""

    def __init__(self, calibration: StereoCalibration, maps: RectificationMaps) -> None:
        self.calibration = calibration
        self.maps = maps
        K = np.asarray(calibration.K_left)
        self.identity = bool(
            np.all(np.asarray(calibration.D_left) == 0.0)
            and np.allclose(maps.R_left, np.eye(3), rtol=0.0, atol=1e-12)
            and np.allclose(maps.K_rectified, K, rtol=0.0, atol=1e-9)
        )

    def mask(self, mask: BoolArray) -> BoolArray:
        if self.identity:
            return mask
        out = cv2.remap(mask.view(np.uint8), *self.maps.map_left,
                        interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=0)
        return np.asarray(out, dtype=np.uint8) > 0

    def pixels(self, uv: FloatArray) -> FloatArray:
        if self.identity:
            return uv
        out = np.full(uv.shape, np.nan)
        finite = np.isfinite(uv).all(axis=1)
        if finite.any():
            moved = cv2.undistortPoints(
                uv[finite].reshape(-1, 1, 2), np.asarray(self.calibration.K_left),
                np.asarray(self.calibration.D_left), R=self.maps.R_left, P=self.maps.P_left,
            )
            out[finite] = np.asarray(moved, dtype=np.float64).reshape(-1, 2)
        return out

    def cloud(self, cloud: FloatArray) -> FloatArray:
        """An organised cloud in the unrectified left camera → ``ecm_left`` on its grid."""
        if self.identity:
            return cloud
        rotated = np.ascontiguousarray(cloud @ self.maps.R_left.T)
        out = cv2.remap(rotated, *self.maps.map_left, interpolation=cv2.INTER_NEAREST,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=(math.nan,) * 3)
        return np.asarray(out, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Pipeline
# --------------------------------------------------------------------------------------------


class PerceptionClock(Protocol):
    """What perception needs of a clock (the executive's ``Clock`` satisfies it)."""

    def now(self) -> float: ...


@dataclass(frozen=True)
class FrameReport:
    """Diagnostics of the last processed frame, beyond what a Scene carries.

    Attributes:
        sequence: of the frame.
        timings: stage name → wall seconds (``cloud``, ``segmentation``, ``boundary``,
            ``keypoints``, ``tracking``, ``total``).
        boundary: the extractor's full result (pixels, side, notes), or ``None``.
        keypoints: the detections as the backend gave them (unrectified pixels), or ``None``.
        keypoint_pixels: instrument → (K, 2) rectified pixels that were lifted.
        keypoint_points: instrument → (K, 3) lifted points, NaN where unmeasured.
        segmentation_notes, keypoint_notes: the backends' notes.
    """

    sequence: int
    timings: Mapping[str, float]
    boundary: BoundaryResult | None = None
    keypoints: KeypointDetections | None = None
    keypoint_pixels: Mapping[str, FloatArray] = field(default_factory=dict)
    keypoint_points: Mapping[str, FloatArray] = field(default_factory=dict)
    segmentation_notes: tuple[str, ...] = ()
    keypoint_notes: tuple[str, ...] = ()


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class PerceptionPipeline:
    """One stereo frame → one Scene. Holds the Kalman tracks, so frames must come in order.

    Args:
        calibration: of the camera the frames come from.
        segmentation: masks of the left image; ``None`` runs without masks (no boundary).
        keypoints: instrument keypoints; ``None`` runs without instrument tracks.
        cloud: ``"stereo"`` (SGBM) or ``"depth"`` (``frame.depth``, the twin's rendering).
    """

    def __init__(
        self,
        calibration: StereoCalibration,
        segmentation: SegmentationBackend | None,
        keypoints: KeypointBackend | None = None,
        *,
        cloud: Literal["stereo", "depth"] = "stereo",
        stereo: StereoParams | None = None,
        boundary: BoundaryParams | None = None,
        lifting: LiftingParams | None = None,
        tracking: TrackingParams | None = None,
        boundary_memory: BoundaryMemoryParams | None = None,
        max_frame_age: float = 0.3,
    ) -> None:
        if cloud not in ("stereo", "depth"):
            raise ValueError(f"cloud must be 'stereo' or 'depth', got {cloud!r}")
        self.calibration = calibration
        self.segmentation = segmentation
        self.keypoints = keypoints
        self.cloud_source = cloud
        self.boundary_params = boundary or BoundaryParams()
        self.lifting_params = lifting or LiftingParams()
        self.tracking_params = tracking or TrackingParams()
        self.max_frame_age = max_frame_age
        self.matcher = StereoMatcher(calibration, stereo) if cloud == "stereo" else None
        maps = self.matcher.maps if self.matcher is not None else rectification_maps(calibration)
        self.rectifier = _LeftRectifier(calibration, maps)
        self.trackers = {i.value: InstrumentTracker(i, self.tracking_params) for i in Instrument}
        self.boundary_memory = BoundaryMemory(boundary_memory)
        self._rays: FloatArray | None = None
        #: where the executive says the boundary is attached (BoundaryPriorSink); replaced, never
        #: mutated, so a frame in flight on the service's thread keeps the one it started with
        self._boundary_prior: FloatArray = np.zeros((0, 3))
        self.last_report: FrameReport | None = None
        #: exceptions raised inside backends and stages, turned into Scene errors
        self.exceptions = 0

    @classmethod
    def from_config(cls, config: PerceptionConfig,
                    calibration: StereoCalibration) -> PerceptionPipeline:
        return cls(
            calibration,
            config.segmentation.build(),
            config.keypoints.build() if config.keypoints is not None else None,
            cloud=config.cloud,
            stereo=config.stereo,
            boundary=config.boundary,
            lifting=config.lifting,
            tracking=config.tracking,
            boundary_memory=config.boundary_memory,
            max_frame_age=config.max_frame_age,
        )

    def set_boundary_prior(self, points: npt.ArrayLike | None) -> None:
        """Advice for the boundary extractor (:class:`perception.scene.BoundaryPriorSink`)."""
        self._boundary_prior = as_boundary_prior(points)

    def reset_tracks(self) -> None:
        self.trackers = {i.value: InstrumentTracker(i, self.tracking_params) for i in Instrument}

    # ------------------------------------------------------------------ one frame
    def process(self, frame: StereoFrame, clock: PerceptionClock) -> Scene:
        """The Scene of ``frame``; never raises (a failure is a Scene with ``errors``)."""
        try:
            return self._process(frame, clock)
        except Exception as exc:  # a bug of ours must still not reach the tick loop
            self.exceptions += 1
            return Scene.empty(frame.stamp, clock.now(), f"pipeline: {_describe(exc)}",
                               sequence=frame.sequence)

    def _process(self, frame: StereoFrame, clock: PerceptionClock) -> Scene:
        started = time.perf_counter()
        timings: dict[str, float] = {}
        errors: list[str] = []
        age = clock.now() - frame.stamp
        if age > self.max_frame_age:
            errors.append(f"stale frame: captured {age * 1e3:.0f} ms ago "
                          f"(> {self.max_frame_age * 1e3:.0f} ms)")

        t = time.perf_counter()
        cloud, valid_fraction = self._stage("cloud", errors, self._cloud, frame) or (None, 0.0)
        timings["cloud"] = time.perf_counter() - t

        t = time.perf_counter()
        segmentation = self._stage("segmentation", errors, self._segment, frame)
        masks: dict[str, BoolArray] = {}
        confidence: dict[str, float] = {}
        occluders: BoolArray | None = None
        own_masks: dict[str, BoolArray] = {}
        if segmentation is not None:
            confidence = dict(segmentation.confidence)
            masks = {name: self.rectifier.mask(np.asarray(mask, dtype=bool))
                     for name, mask in segmentation.masks.items()}
            if segmentation.instruments is not None:
                occluders = self.rectifier.mask(np.asarray(segmentation.instruments, dtype=bool))
            own_masks = {name: self.rectifier.mask(np.asarray(mask, dtype=bool))
                         for name, mask in segmentation.instrument_masks.items()}
            if occluders is not None:
                for instrument in Instrument:  # one class for all: each lifts from it
                    own_masks.setdefault(instrument.value, occluders)
        timings["segmentation"] = time.perf_counter() - t

        t = time.perf_counter()
        boundary = self._stage("boundary", errors, self._boundary, masks, occluders, cloud)
        timings["boundary"] = time.perf_counter() - t

        t = time.perf_counter()
        detections = self._stage("keypoints", errors, self._detect, frame)
        pixels, points = self._lift(detections, cloud, own_masks, frame.stamp)
        timings["keypoints"] = time.perf_counter() - t

        t = time.perf_counter()
        instruments = self._track(frame.stamp, detections, points, errors)
        timings["tracking"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - started

        self.last_report = FrameReport(
            sequence=frame.sequence,
            timings=MappingProxyType(timings),
            boundary=boundary,
            keypoints=detections,
            keypoint_pixels=MappingProxyType(pixels),
            keypoint_points=MappingProxyType(points),
            segmentation_notes=segmentation.notes if segmentation is not None else (),
            keypoint_notes=detections.notes if detections is not None else (),
        )
        measured = boundary if boundary is not None and boundary.ok else None
        merged = self.boundary_memory.merge(
            frame.stamp,
            measured.boundary_points if measured is not None else np.zeros((0, 3)),
            measured.boundary_pixels if measured is not None else np.zeros((0, 2)),
            occluders,
        )
        occluded = (boundary.occluded_points / boundary.contour_points
                    if boundary is not None and boundary.contour_points else 0.0)
        quality = SceneQuality(
            occluded_contour_fraction=float(occluded),
            boundary_prior_points=boundary.prior_points if boundary is not None else 0,
            boundary_prior_support=measured.prior_support if measured is not None else 0,
            carried_boundary_points=merged.carried,
            boundary_points=measured.boundary_count if measured is not None else 0,
            skeleton_points=boundary.skeleton_count if boundary is not None else 0,
            cloud_valid_fraction=valid_fraction,
            mask_confidence=confidence,
        )
        return Scene(
            stamp=frame.stamp,
            completed=clock.now(),
            sequence=frame.sequence,
            masks=masks,
            cloud=cloud,
            skeleton_points=(boundary.skeleton_points if boundary is not None
                             else np.zeros((0, 3))),
            boundary_points=merged.points,
            surface_frame=measured.surface_frame if measured is not None else None,
            boundary_deviation=measured.deviation_mean if measured is not None else None,
            boundary_deviation_max=measured.deviation_max if measured is not None else None,
            grasp_point=measured.grasp_point if measured is not None else None,
            instruments=instruments,
            quality=quality,
            errors=tuple(errors),
            projection=self.rectifier.maps.P_left,
            instrument_mask=occluders,
        )

    def _stage(self, name: str, errors: list[str], function: Callable[..., Any],
               *args: Any) -> Any:
        """Run one stage; its exception becomes a line of ``errors`` and a ``None`` result."""
        try:
            return function(*args, errors)
        except Exception as exc:  # backends are plug-ins: any failure is theirs to report
            self.exceptions += 1
            errors.append(f"{name}: {_describe(exc)}")
            return None

    # ------------------------------------------------------------------ stages
    def _cloud(self, frame: StereoFrame, errors: list[str]) -> tuple[FloatArray | None, float]:
        if self.matcher is not None:
            result = self.matcher.compute(frame)
            if result.error is not None:
                errors.append(f"cloud: {result.error}")
            return result.cloud, result.valid_fraction
        if frame.depth is None:
            errors.append("cloud: frame has no rendered depth (cloud: depth)")
            return None, 0.0
        depth = np.asarray(frame.depth)
        if depth.shape != frame.left.shape[:2]:
            errors.append(f"cloud: depth {depth.shape} does not match the image "
                          f"{frame.left.shape[:2]}")
            return None, 0.0
        if self._rays is None or self._rays.shape[:2] != depth.shape:
            # cloud_from_depth of unit depth gives the rays (x/z, y/z, 1) once per grid, so each
            # frame costs one multiplication instead of building the pixel grid again.
            self._rays = cloud_from_depth(np.ones(depth.shape), self.calibration.K_left)
        z = np.where(np.isfinite(depth) & (depth > 0.0), depth, np.nan)
        cloud = self.rectifier.cloud(self._rays * z[..., None])
        valid = np.isfinite(cloud[..., 2])
        fraction = float(valid.mean()) if valid.size else 0.0
        if not valid.any():
            errors.append("cloud: rendered depth has no valid pixel")
            return None, 0.0
        return cloud, fraction

    def _segment(self, frame: StereoFrame, errors: list[str]) -> SegmentationResult | None:
        if self.segmentation is None:
            errors.append("segmentation: no backend configured")
            return None
        result = self.segmentation.segment(frame)
        if result.error is not None:
            errors.append(f"segmentation: {result.error}")
            return None
        shape = frame.left.shape[:2]
        wrong = [n for n, m in result.masks.items() if np.asarray(m).shape != shape]
        if wrong:
            errors.append(f"segmentation: mask(s) {', '.join(wrong)} do not match the image "
                          f"{shape}")
            return None
        return result

    def _boundary(self, masks: Mapping[str, BoolArray], occluders: BoolArray | None,
                  cloud: FloatArray | None, errors: list[str]) -> BoundaryResult | None:
        gallbladder = masks.get(TissueClass.GALLBLADDER.value)
        liver = masks.get(TissueClass.LIVER.value)
        if cloud is None or gallbladder is None or liver is None:
            missing = [n for n, v in (("cloud", cloud), ("gallbladder mask", gallbladder),
                                      ("liver mask", liver)) if v is None]
            errors.append(f"boundary: not computed, no {' and no '.join(missing)}")
            return None
        result = extract_boundary(gallbladder, liver, masks.get(TissueClass.LIVER_BED.value),
                                  cloud, self.boundary_params, instruments=occluders,
                                  prior=self._boundary_prior)
        if result.error is not None:
            errors.append(f"boundary: {result.error}")
        else:
            if result.side_by_prior is not None:
                errors.append(f"boundary: {result.side_by_prior}")
            if result.quality is BoundaryQuality.DEGRADED and result.occluded_points:
                hidden = "; ".join(n for n in result.notes if "occluded" in n)
                errors.append(f"boundary: degraded, {hidden}")
            weak = "; ".join(result.notes)
            if result.surface_frame is None:
                errors.append(f"surface frame: not computed ({weak or 'no reason given'})")
            if result.grasp_point is None:
                errors.append("grasp point: not computed (no surface frame)")
        return result

    def _detect(self, frame: StereoFrame, errors: list[str]) -> KeypointDetections | None:
        if self.keypoints is None:
            return None
        result = self.keypoints.detect(frame)
        if result.error is not None:
            errors.append(f"keypoints: {result.error}")
            return None
        return result

    def _lift(
        self,
        detections: KeypointDetections | None,
        cloud: FloatArray | None,
        own_masks: Mapping[str, BoolArray],
        stamp: float,
    ) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
        """Keypoints onto the rectified grid and into 3D, each instrument from its own pixels.

        With an instrument mask (the oracle's per-tool labels, or the builtin network's single
        instrument class), a keypoint is measured only on that mask, so one between open jaws
        is NaN instead of the tissue behind them; without segmentation, the plain window
        median. A confirmed track's prediction picks the depth layer of a window that holds
        two of its tool (:mod:`perception.lifting`).
        """
        pixels: dict[str, FloatArray] = {}
        points: dict[str, FloatArray] = {}
        if detections is None:
            return pixels, points
        for name, uv in detections.points.items():
            rectified = self.rectifier.pixels(np.asarray(uv, dtype=np.float64))
            pixels[name] = rectified
            if cloud is None:
                points[name] = np.full((rectified.shape[0], 3), np.nan)
            else:
                tracker = self.trackers.get(name)
                priors = tracker.predicted(stamp) if tracker is not None else None
                points[name] = lift_points(rectified, cloud, self.lifting_params,
                                           mask=own_masks.get(name), priors=priors)
        return pixels, points

    def _track(
        self,
        stamp: float,
        detections: KeypointDetections | None,
        points: Mapping[str, FloatArray],
        errors: list[str],
    ) -> dict[str, InstrumentEstimate]:
        if self.keypoints is None:
            return {}
        out: dict[str, InstrumentEstimate] = {}
        for name, tracker in self.trackers.items():
            try:
                estimate = tracker.update(stamp, points.get(name))
            except Exception as exc:  # a tracker failing must not take the frame down
                self.exceptions += 1
                errors.append(f"tracking {name}: {_describe(exc)}")
                continue
            out[name] = estimate
            if estimate.tip is None:
                anchor = TIP_ANCHOR[Instrument(name)]
                seen = detections is not None and detections.detected(name) > 0
                why = "not detected" if not seen else "anchor keypoint not measured"
                errors.append(f"{name}: tip not tracked ({anchor} lost; {why})")
        return out


# --------------------------------------------------------------------------------------------
# Service
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ServiceStats:
    """Counters of a :class:`PerceptionService`.

    Attributes:
        captures: frames taken from the camera.
        frames_processed: frames turned into a Scene.
        frames_dropped: frames the camera produced that were never processed (sequence gaps).
        frames_repeated: captures that returned a frame already processed (not re-processed).
        scenes_with_errors: Scenes with at least one line in ``errors``.
        capture_errors: captures that raised.
        latency_mean, latency_max, latency_last: ``completed - stamp`` on the service's clock,
            seconds (0 in lock step on a simulated clock, which does not move while processing).
        processing_mean, processing_max, processing_last: wall seconds per processed frame.
    """

    captures: int = 0
    frames_processed: int = 0
    frames_dropped: int = 0
    frames_repeated: int = 0
    scenes_with_errors: int = 0
    capture_errors: int = 0
    latency_mean: float | None = None
    latency_max: float | None = None
    latency_last: float | None = None
    processing_mean: float | None = None
    processing_max: float | None = None
    processing_last: float | None = None


class PerceptionService:
    """Offers the newest Scene of ``camera`` through :meth:`latest` (a ``SceneSource``).

    Args:
        camera: the stereo camera.
        pipeline: turns frames into Scenes.
        clock: stamps ``completed`` and, in lock step, says when a frame is due.
        period: seconds between captures (lock step: of ``clock`` time; thread: a minimum
            interval, of wall time, on top of the camera's own pacing).
        mode: ``"thread"`` — a background thread captures and processes continuously
            (:meth:`start`/:meth:`stop`, or use as a context manager); ``"lockstep"`` —
            :meth:`latest` captures and processes a frame whenever one is due on ``clock``, on
            the caller's thread, and otherwise returns the last Scene: deterministic.
    """

    def __init__(
        self,
        camera: StereoCamera,
        pipeline: PerceptionPipeline,
        clock: PerceptionClock,
        *,
        period: float = 0.1,
        mode: Literal["thread", "lockstep"] = "thread",
    ) -> None:
        if mode not in ("thread", "lockstep"):
            raise ValueError(f"mode must be 'thread' or 'lockstep', got {mode!r}")
        if not (period >= 0.0 and math.isfinite(period)):
            raise ValueError(f"period must be finite and ≥ 0, got {period}")
        self.camera = camera
        self.pipeline = pipeline
        self.clock = clock
        self.period = float(period)
        self.mode = mode
        self._latest: Scene | None = None
        self._lock = threading.Lock()
        self._published = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_due: float | None = None
        self._last_sequence: int | None = None
        self._counts = dict.fromkeys(
            ("captures", "processed", "dropped", "repeated", "with_errors", "capture_errors"), 0
        )
        self._latency_sum = self._processing_sum = 0.0
        self._latency_max = self._processing_max = -math.inf
        self._latency_last: float | None = None
        self._processing_last: float | None = None

    # ------------------------------------------------------------------ SceneSource
    def latest(self) -> Scene | None:
        """The newest Scene (``None`` before the first); in lock step, processes a due frame."""
        if self.mode == "lockstep":
            now = self.clock.now()
            if self._next_due is None or now >= self._next_due - 1e-9:
                self.step()
                self._schedule(now)
        return self._latest

    def set_boundary_prior(self, points: npt.ArrayLike | None) -> None:
        """:class:`perception.scene.BoundaryPriorSink`: advice for the frames processed from
        now on (the pipeline's :meth:`PerceptionPipeline.set_boundary_prior`)."""
        self.pipeline.set_boundary_prior(points)

    def _schedule(self, now: float) -> None:
        if self.period == 0.0:
            self._next_due = now
            return
        due = now if self._next_due is None else self._next_due
        # Next slot of the fixed grid after now: a late caller does not shift the grid.
        missed = math.floor((now - due) / self.period + 1e-9) + 1
        self._next_due = due + max(missed, 1) * self.period

    # ------------------------------------------------------------------ one cycle
    def step(self) -> Scene | None:
        """Capture one frame and process it now, whatever the mode; the Scene published.

        Returns the new Scene, or the previous one when the camera repeated a processed frame.
        """
        try:
            frame = self.camera.capture()
        except Exception as exc:  # the camera is a driver: its failure is reported, not raised
            with self._lock:
                self._counts["captures"] += 1
                self._counts["capture_errors"] += 1
                previous = self._latest
            stamp = previous.stamp if previous is not None else -math.inf
            scene = Scene.empty(stamp, self.clock.now(), f"camera: {_describe(exc)}")
            self._publish(scene, None)
            return scene
        with self._lock:
            self._counts["captures"] += 1
            last = self._last_sequence
            if last is not None and frame.sequence <= last:
                self._counts["repeated"] += 1
                return self._latest
            if last is not None:
                self._counts["dropped"] += frame.sequence - last - 1
            self._last_sequence = frame.sequence
        started = time.perf_counter()
        scene = self.pipeline.process(frame, self.clock)
        self._publish(scene, time.perf_counter() - started)
        return scene

    def _publish(self, scene: Scene, processing: float | None) -> None:
        with self._published:
            self._latest = scene
            if scene.errors:
                self._counts["with_errors"] += 1
            if processing is not None:
                self._counts["processed"] += 1
                latency = scene.completed - scene.stamp
                self._latency_sum += latency
                self._latency_max = max(self._latency_max, latency)
                self._latency_last = latency
                self._processing_sum += processing
                self._processing_max = max(self._processing_max, processing)
                self._processing_last = processing
            self._published.notify_all()

    @property
    def stats(self) -> ServiceStats:
        with self._lock:
            c, n = self._counts, self._counts["processed"]
            return ServiceStats(
                captures=c["captures"],
                frames_processed=n,
                frames_dropped=c["dropped"],
                frames_repeated=c["repeated"],
                scenes_with_errors=c["with_errors"],
                capture_errors=c["capture_errors"],
                latency_mean=self._latency_sum / n if n else None,
                latency_max=self._latency_max if n else None,
                latency_last=self._latency_last,
                processing_mean=self._processing_sum / n if n else None,
                processing_max=self._processing_max if n else None,
                processing_last=self._processing_last,
            )

    # ------------------------------------------------------------------ thread mode
    def start(self) -> PerceptionService:
        """Start the background thread (thread mode; a no-op in lock step)."""
        if self.mode != "thread" or self._thread is not None:
            return self
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="perception", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the background thread and wait for it (at most ``timeout`` s)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout)
            if thread.is_alive():
                raise RuntimeError(f"perception thread did not stop within {timeout} s "
                                   "(camera capture blocked?)")

    close = stop

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        while not self._stop.is_set():
            began = time.monotonic()
            self.step()
            if self.period > 0.0:
                self._stop.wait(max(0.0, self.period - (time.monotonic() - began)))

    def wait_for(self, sequence: int, timeout: float) -> Scene | None:
        """Block until a Scene of at least ``sequence`` is published (thread mode; tools, tests).

        Returns that Scene, or ``None`` after ``timeout`` wall seconds.
        """
        deadline = time.monotonic() + timeout
        with self._published:
            while self._latest is None or self._latest.sequence < sequence:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self._published.wait(remaining):
                    return None
            return self._latest

    def __enter__(self) -> PerceptionService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def build_service(
    config: PerceptionConfig,
    camera: StereoCamera,
    clock: PerceptionClock,
) -> PerceptionService:
    """Pipeline and service from one config (``mode`` and ``period`` from the config)."""
    pipeline = PerceptionPipeline.from_config(config, camera.calibration)
    return PerceptionService(camera, pipeline, clock, period=config.period, mode=config.mode)

