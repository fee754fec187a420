"""Tissue segmentation behind one interface (DESIGN §9).

Every backend — the project's small torch network, an optional YOLO11 backend, and the oracle
here — answers :meth:`SegmentationBackend.segment` with a :class:`SegmentationResult`: one
boolean mask per tissue class and a confidence per class. A backend that has nothing to say
(a dropped frame, a frame without the input it needs) returns a result with ``error`` set and no
masks, never an exception and never last frame's masks.

:class:`OracleSegmentation` reads the digital twin's ground-truth label map and degrades it on
purpose, reproducibly: boundary jitter (random erosion or dilation per class), dropped frames and
class confusion (a disc of one class relabelled as another, e.g. liver taken for liver bed).
Its random numbers are drawn from ``(seed, frame.sequence)``, so the same frame always gets the
same noise whatever order frames are segmented in.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from perception.scene import LABELS, BoolArray, StereoFrame, TissueClass

__all__ = [
    "TISSUE_CLASSES",
    "OracleNoise",
    "OracleSegmentation",
    "SegmentationBackend",
    "SegmentationResult",
]

#: The classes every backend reports, in this order.
TISSUE_CLASSES: tuple[str, ...] = tuple(c.value for c in TissueClass)

# Confusions a real model makes (the paper: liver vs liver bed is the hard pair).
_CONFUSABLE: Mapping[str, str] = MappingProxyType(
    {
        TissueClass.LIVER.value: TissueClass.LIVER_BED.value,
        TissueClass.LIVER_BED.value: TissueClass.LIVER.value,
        TissueClass.GALLBLADDER.value: TissueClass.LIVER.value,
    }
)


@dataclass(frozen=True)
class SegmentationResult:
    """Per-class masks of one frame.

    Attributes:
        masks: class name (:class:`TissueClass` value) → H×W bool; empty when ``error`` is set.
        confidence: class name → [0, 1]; for the oracle, the IoU of the noisy mask with the
            ground truth (1.0 for a class absent from both).
        stamp, sequence: of the source frame.
        error: why there are no masks, or ``None``.
    """

    masks: Mapping[str, BoolArray]
    confidence: Mapping[str, float]
    stamp: float
    sequence: int
    error: str | None = None
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        frozen = {}
        for name, mask in self.masks.items():
            view = np.asarray(mask, dtype=bool).view()
            view.flags.writeable = False
            frozen[name] = view
        object.__setattr__(self, "masks", MappingProxyType(frozen))
        object.__setattr__(self, "confidence", MappingProxyType(dict(self.confidence)))

    @property
    def ok(self) -> bool:
        return self.error is None

    @classmethod
    def failed(cls, frame: StereoFrame, error: str) -> SegmentationResult:
        return cls({}, dict.fromkeys(TISSUE_CLASSES, 0.0), frame.stamp, frame.sequence, error)


@runtime_checkable
class SegmentationBackend(Protocol):
    """What the perception service calls once per frame."""

    def segment(self, frame: StereoFrame) -> SegmentationResult:
        """Masks of the left image of ``frame``; never raises for bad input."""
        ...


class OracleNoise(BaseModel):
    """How the oracle degrades the ground truth. All zero (the default) is the exact truth."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = 0
    boundary_jitter_px: int = Field(
        0, ge=0, description="per class and frame, erode or dilate by up to this many pixels"
    )
    drop_probability: float = Field(0.0, ge=0.0, le=1.0, description="frames with no result")
    confusion_probability: float = Field(
        0.0, ge=0.0, le=1.0, description="per frame: relabel a disc of one class as another"
    )
    confusion_radius_px: int = Field(15, ge=1)


class OracleSegmentation:
    """Ground truth from ``frame.labels`` (the twin's label map), with seeded noise."""

    def __init__(self, noise: OracleNoise | None = None) -> None:
        self.noise = noise or OracleNoise()

    def segment(self, frame: StereoFrame) -> SegmentationResult:
        if frame.labels is None:
            return SegmentationResult.failed(frame, "frame has no ground-truth labels")
        labels = np.asarray(frame.labels)
        if labels.ndim != 2 or labels.shape != frame.left.shape[:2]:
            return SegmentationResult.failed(
                frame, f"label map {labels.shape} does not match the image {frame.left.shape[:2]}"
            )
        truth = {name: labels == LABELS[name] for name in TISSUE_CLASSES}
        noise = self.noise
        rng = np.random.default_rng([noise.seed, max(frame.sequence, 0)])
        # Draw every random number in a fixed order so that one kind of noise being switched
        # off does not change the others.
        dropped = rng.random() < noise.drop_probability
        confuse = rng.random() < noise.confusion_probability
        confusion_pick = rng.random(3)
        jitter = rng.integers(-noise.boundary_jitter_px, noise.boundary_jitter_px + 1,
                              size=len(TISSUE_CLASSES))
        if dropped:
            return SegmentationResult.failed(frame, "frame dropped (oracle noise)")

        masks = {name: mask.copy() for name, mask in truth.items()}
        notes: list[str] = []
        if confuse:
            note = self._confuse(masks, confusion_pick)
            if note:
                notes.append(note)
        for name, radius in zip(TISSUE_CLASSES, jitter.tolist(), strict=True):
            if radius:
                masks[name] = _morph(masks[name], radius)
        confidence = {name: _iou(masks[name], truth[name]) for name in TISSUE_CLASSES}
        return SegmentationResult(
            masks, confidence, frame.stamp, frame.sequence, notes=tuple(notes)
        )

    def _confuse(self, masks: dict[str, BoolArray], pick: np.ndarray) -> str | None:
        present = [name for name in TISSUE_CLASSES if masks[name].any()]
        if not present:
            return None
        source = present[min(int(pick[0] * len(present)), len(present) - 1)]
        target = _CONFUSABLE[source]
        rows, cols = np.nonzero(masks[source])
        i = min(int(pick[1] * rows.size), rows.size - 1)
        disc = np.zeros(masks[source].shape, dtype=np.uint8)
        cv2.circle(disc, (int(cols[i]), int(rows[i])), self.noise.confusion_radius_px, 1, -1)
        region = (disc > 0) & masks[source]
        masks[source] &= ~region
        masks[target] |= region
        return f"{int(region.sum())} px of {source} labelled {target}"


def _morph(mask: BoolArray, radius: int) -> BoolArray:
    """Dilate (radius > 0) or erode (radius < 0) with a disc."""
    size = 2 * abs(radius) + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    op = cv2.dilate if radius > 0 else cv2.erode
    return np.asarray(op(mask.view(np.uint8), kernel), dtype=np.uint8) > 0


def _iou(a: BoolArray, b: BoolArray) -> float:
    union = int(np.count_nonzero(a | b))
    if union == 0:
        return 1.0
    return float(np.count_nonzero(a & b) / union)
