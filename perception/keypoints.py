"""Instrument keypoints in the left image, behind one interface (DESIGN §9).

Every backend — the oracle here, and later a small torch heatmap network and an optional
YOLO11-pose backend — answers :meth:`KeypointBackend.detect` with a :class:`KeypointDetections`:
per instrument (:class:`~perception.scene.Instrument` value) a (K, 2) array of pixel
coordinates (u right, v down) in :data:`~perception.scene.KEYPOINTS` order and a (K,)
confidence in [0, 1]. A keypoint that was not detected is NaN in both coordinates and has
confidence 0 — never a guess. A backend with nothing to say for a whole frame returns a result
with ``error`` set, never an exception and never last frame's points.

Pixels are in the **unrectified** left image, as the camera delivers it; the perception service
brings them into the rectified frame of the cloud (:mod:`perception.service`).

:class:`OracleKeypoints` reads the digital twin's ground truth (``StereoFrame.keypoints``) and
degrades it on purpose, reproducibly: Gaussian pixel jitter, per-keypoint dropouts and whole
dropped frames. Its random numbers come from ``(seed, frame.sequence)``, as the oracle
segmentation's do, so a frame always gets the same noise whatever order frames come in.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from perception.scene import KEYPOINTS, FloatArray, Instrument, StereoFrame

__all__ = [
    "INSTRUMENTS",
    "KeypointBackend",
    "KeypointDetections",
    "OracleKeypointNoise",
    "OracleKeypoints",
]

#: The instruments every backend reports, in this order.
INSTRUMENTS: tuple[str, ...] = tuple(i.value for i in Instrument)


def _frozen(array: FloatArray) -> FloatArray:
    out = np.array(array, dtype=np.float64)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class KeypointDetections:
    """Keypoints of one frame, every instrument.

    Attributes:
        points: instrument value → (K, 2) pixels in the unrectified left image, NaN where not
            detected; empty when ``error`` is set.
        confidence: instrument value → (K,) in [0, 1], 0 where not detected.
        stamp, sequence: of the source frame.
        error: why there are no detections at all, or ``None``.
        notes: what is weak about a result that exists.
    """

    points: Mapping[str, FloatArray]
    confidence: Mapping[str, FloatArray]
    stamp: float
    sequence: int
    error: str | None = None
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        points = {}
        confidence = {}
        for name, uv in self.points.items():
            k = len(KEYPOINTS[Instrument(name)])
            array = np.asarray(uv, dtype=np.float64)
            if array.shape != (k, 2):
                raise ValueError(f"{name} keypoints must have shape ({k}, 2), got {array.shape}")
            points[name] = _frozen(array)
            conf = np.asarray(self.confidence.get(name, np.zeros(k)), dtype=np.float64)
            if conf.shape != (k,):
                raise ValueError(f"{name} confidence must have shape ({k},), got {conf.shape}")
            conf = np.where(np.isfinite(array).all(axis=1), conf, 0.0)
            confidence[name] = _frozen(conf)
        object.__setattr__(self, "points", MappingProxyType(points))
        object.__setattr__(self, "confidence", MappingProxyType(confidence))

    @property
    def ok(self) -> bool:
        return self.error is None

    def detected(self, instrument: Instrument | str) -> int:
        """How many keypoints of ``instrument`` were detected."""
        uv = self.points.get(Instrument(instrument).value)
        return 0 if uv is None else int(np.isfinite(uv).all(axis=1).sum())

    @classmethod
    def failed(cls, frame: StereoFrame, error: str) -> KeypointDetections:
        return cls({}, {}, frame.stamp, frame.sequence, error)


@runtime_checkable
class KeypointBackend(Protocol):
    """What the perception service calls once per frame."""

    def detect(self, frame: StereoFrame) -> KeypointDetections:
        """Keypoints in the left image of ``frame``; never raises for bad input."""
        ...


class OracleKeypointNoise(BaseModel):
    """How the oracle degrades the ground truth. All zero (the default) is the exact truth."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = 0
    pixel_std: float = Field(0.0, ge=0.0, description="Gaussian jitter per coordinate, pixels")
    drop_probability: float = Field(
        0.0, ge=0.0, le=1.0, description="per keypoint and frame: reported as not detected"
    )
    frame_drop_probability: float = Field(
        0.0, ge=0.0, le=1.0, description="frames with no detections at all (error set)"
    )


class OracleKeypoints:
    """Ground truth from ``frame.keypoints`` (the twin's projected sites), with seeded noise.

    Confidence is 1 for a keypoint reported as detected and 0 otherwise: the oracle knows no
    better, and a made-up score would suggest it does.
    """

    def __init__(self, noise: OracleKeypointNoise | None = None) -> None:
        self.noise = noise or OracleKeypointNoise()

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> OracleKeypoints:
        """The backend-table constructor: ``options`` are :class:`OracleKeypointNoise` fields."""
        return cls(OracleKeypointNoise.model_validate(dict(options)))

    def detect(self, frame: StereoFrame) -> KeypointDetections:
        if frame.keypoints is None:
            return KeypointDetections.failed(frame, "frame has no ground-truth keypoints")
        noise = self.noise
        rng = np.random.default_rng([noise.seed, max(frame.sequence, 0)])
        # Fixed draw order and sizes, so switching one kind of noise off leaves the others.
        frame_dropped = rng.random() < noise.frame_drop_probability
        draws = {
            name: (rng.standard_normal((len(KEYPOINTS[Instrument(name)]), 2)),
                   rng.random(len(KEYPOINTS[Instrument(name)])))
            for name in INSTRUMENTS
        }
        if frame_dropped:
            return KeypointDetections.failed(frame, "frame dropped (oracle noise)")
        points: dict[str, FloatArray] = {}
        confidence: dict[str, FloatArray] = {}
        notes: list[str] = []
        height, width = frame.left.shape[:2]
        for name in INSTRUMENTS:
            k = len(KEYPOINTS[Instrument(name)])
            truth = frame.keypoints.get(name)
            if truth is None or np.asarray(truth).shape != (k, 2):
                if truth is not None:
                    notes.append(f"{name}: ground truth of shape {np.asarray(truth).shape} ignored")
                points[name] = np.full((k, 2), np.nan)
                confidence[name] = np.zeros(k)
                continue
            jitter, drop = draws[name]
            uv = np.array(truth, dtype=np.float64) + noise.pixel_std * jitter
            uv[drop < noise.drop_probability] = np.nan
            # Jitter must not carry a point outside the image: that would be a detection of
            # something the image does not show.
            outside = (uv[:, 0] < 0) | (uv[:, 0] > width - 1)
            outside |= (uv[:, 1] < 0) | (uv[:, 1] > height - 1)
            uv[outside] = np.nan
            points[name] = uv
            confidence[name] = np.asarray(np.isfinite(uv).all(axis=1), dtype=np.float64)
        return KeypointDetections(points, confidence, frame.stamp, frame.sequence,
                                  notes=tuple(notes))
