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

:class:`BuiltinSegmentation` is the project's own network (:mod:`perception.models.unet`,
trained on twin renders by ``surgex train seg``, weights shipped in ``perception/weights``).
It imports torch only when it first runs (or on :meth:`BuiltinSegmentation.load`), so importing
perception, or loading a tree that names it, never imports torch.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from perception.scene import LABELS, BoolArray, StereoFrame, TissueClass, UInt8Array

__all__ = [
    "BUILTIN_WEIGHTS",
    "INSTRUMENT_CLASS",
    "TISSUE_CLASSES",
    "BuiltinModelInfo",
    "BuiltinPrediction",
    "BuiltinSegmentation",
    "OracleNoise",
    "OracleSegmentation",
    "SegmentationBackend",
    "SegmentationResult",
    "upsampled_argmax",
]

#: The classes every backend reports, in this order.
TISSUE_CLASSES: tuple[str, ...] = tuple(c.value for c in TissueClass)

#: The shipped weights of :class:`BuiltinSegmentation` (metadata beside them, ``.json``).
BUILTIN_WEIGHTS: Path = Path(__file__).resolve().parent / "weights" / "seg_unet.pt"

#: Label-map values of the instruments (perception.scene.LABELS names = Instrument values).
_INSTRUMENT_LABELS: tuple[str, ...] = ("fbf", "pch")

#: The builtin network's class for all instruments together.
INSTRUMENT_CLASS = "instrument"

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
        instruments: H×W bool of instrument pixels (all instruments), or ``None`` when the
            backend does not say; consumers treat them as occluders of the tissue behind.
        instrument_masks: per instrument value (``"fbf"``, ``"pch"``), where a backend tells
            the instruments apart (the oracle); empty otherwise.
    """

    masks: Mapping[str, BoolArray]
    confidence: Mapping[str, float]
    stamp: float
    sequence: int
    error: str | None = None
    notes: tuple[str, ...] = field(default=())
    instruments: BoolArray | None = None
    instrument_masks: Mapping[str, BoolArray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        frozen = {}
        for name, mask in self.masks.items():
            view = np.asarray(mask, dtype=bool).view()
            view.flags.writeable = False
            frozen[name] = view
        object.__setattr__(self, "masks", MappingProxyType(frozen))
        object.__setattr__(self, "confidence", MappingProxyType(dict(self.confidence)))
        if self.instruments is not None:
            view = np.asarray(self.instruments, dtype=bool).view()
            view.flags.writeable = False
            object.__setattr__(self, "instruments", view)
        per_tool = {}
        for name, mask in self.instrument_masks.items():
            view = np.asarray(mask, dtype=bool).view()
            view.flags.writeable = False
            per_tool[name] = view
        object.__setattr__(self, "instrument_masks", MappingProxyType(per_tool))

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
        # Instruments pass through exactly: they are occluders, not the classes under test.
        per_tool = {name: labels == LABELS[name] for name in _INSTRUMENT_LABELS}
        instruments = np.logical_or.reduce(list(per_tool.values()))
        return SegmentationResult(
            masks, confidence, frame.stamp, frame.sequence, notes=tuple(notes),
            instruments=instruments, instrument_masks=per_tool,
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


# --------------------------------------------------------------------------------------------
# Builtin network
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BuiltinModelInfo:
    """The metadata shipped beside the weights (``seg_unet.json``), as far as inference needs it.

    Attributes:
        classes: output-channel names; must include every :data:`TISSUE_CLASSES` name.
        input_size: (width, height) the network sees; images are resized to it.
        mean, std: per-channel normalisation of RGB in [0, 1].
        base_channels: width of the :class:`~perception.models.unet.CompactUNet`.
        raw: the whole JSON document (training seeds, timings, validation IoU, versions).
    """

    classes: tuple[str, ...]
    input_size: tuple[int, int]
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    base_channels: int
    raw: Mapping[str, Any]

    @classmethod
    def read(cls, path: str | Path) -> BuiltinModelInfo:
        """Parse and check a metadata file; :class:`ValueError` names what is wrong."""
        path = Path(path)
        raw = json.loads(path.read_text())
        try:
            classes = tuple(str(c) for c in raw["classes"])
            width, height = (int(v) for v in raw["input_size"])
            mean = tuple(float(v) for v in raw["normalisation"]["mean"])
            std = tuple(float(v) for v in raw["normalisation"]["std"])
            base = int(raw["base_channels"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: malformed segmentation metadata ({exc!r})") from exc
        missing = [c for c in TISSUE_CLASSES if c not in classes]
        if missing:
            raise ValueError(f"{path}: the network has no output for {missing}")
        if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
            raise ValueError(f"{path}: normalisation needs 3 means and 3 positive stds")
        if width % 8 or height % 8 or width <= 0 or height <= 0:
            raise ValueError(f"{path}: input_size {width}x{height} must be multiples of 8")
        return cls(
            classes=classes,
            input_size=(width, height),
            mean=(mean[0], mean[1], mean[2]),
            std=(std[0], std[1], std[2]),
            base_channels=base,
            raw=MappingProxyType(raw),
        )


class BuiltinSegmentation:
    """The project's compact U-Net (DESIGN §9, docs/perception.md "Builtin segmentation").

    The left image is resized (area averaging) to the network's working resolution (320×256
    for the shipped weights), the logits are upsampled bilinearly to the image size and the
    masks are their per-pixel argmax. Confidence per class is the mean max-softmax over the
    class's mask (at the working resolution); for a class the network does not see at all it
    is ``1 − max p(class)`` over the image, i.e. how sure the network is that it is absent.

    Nothing happens at construction (no I/O, no torch): :meth:`load` reads the weights and is
    called by the first :meth:`segment`. A missing or malformed weights file is a set-up error
    and raises (``FileNotFoundError``/``ValueError``); a bad *frame* never raises.

    Args:
        weights: state_dict file; the metadata is the same path with ``.json``. Default: the
            shipped :data:`BUILTIN_WEIGHTS`.
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``…; ``None`` picks CUDA when available.
        threads: if given, ``torch.set_num_threads(threads)`` at load — process-wide, as
            torch's intra-op pool is.
        input_size: (width, height) to run the network at instead of the metadata's (multiples
            of 8). For cost comparisons: the network was trained at the metadata's size, and
            its masks at another scale are less accurate.
    """

    def __init__(
        self,
        weights: str | Path | None = None,
        device: str | None = None,
        threads: int | None = None,
        input_size: tuple[int, int] | None = None,
    ) -> None:
        if input_size is not None and (input_size[0] % 8 or input_size[1] % 8):
            raise ValueError(f"input_size {input_size} must be multiples of 8")
        self.input_size = input_size
        self.weights = Path(weights) if weights is not None else BUILTIN_WEIGHTS
        self.requested_device = device
        self.threads = threads
        self._info: BuiltinModelInfo | None = None
        self._model: Any = None
        self._device: Any = None
        self._tissue_index: dict[str, int] = {}
        self._instrument_index: int | None = None

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> BuiltinSegmentation:
        """The perception config's entry: ``options`` may name weights, device, threads."""
        unknown = sorted(set(options) - {"weights", "device", "threads"})
        if unknown:
            raise ValueError(f"unknown builtin segmentation option(s): {', '.join(unknown)}")
        return cls(options.get("weights"), options.get("device"), options.get("threads"))

    @property
    def info(self) -> BuiltinModelInfo:
        """The weights' metadata (loads the model if needed)."""
        self.load()
        assert self._info is not None
        return self._info

    @property
    def device(self) -> str:
        """Where the network runs (loads the model if needed)."""
        self.load()
        return str(self._device)

    def load(self) -> None:
        """Import torch, read the metadata and the weights, fold batch norm; once."""
        if self._model is not None:
            return
        from perception.models.loading import (
            load_for_inference,
            metadata_path,
            normaliser,
            pick_device,
        )
        from perception.models.unet import CompactUNet

        info = BuiltinModelInfo.read(metadata_path(self.weights, "segmentation"))
        if self.input_size is not None:
            info = replace(info, input_size=self.input_size)
        device = pick_device(self.requested_device, self.threads)
        model = CompactUNet(len(info.classes), info.base_channels)
        fused = load_for_inference(model, self.weights, device)
        self._mean, self._std = normaliser(info.mean, info.std, device)
        self._tissue_index = {name: info.classes.index(name) for name in TISSUE_CLASSES}
        self._instrument_index = (
            info.classes.index(INSTRUMENT_CLASS) if INSTRUMENT_CLASS in info.classes else None
        )
        self._info, self._device, self._model = info, device, fused

    def segment(self, frame: StereoFrame) -> SegmentationResult:
        image = np.asarray(frame.left)
        if image.ndim != 3 or image.shape[2] != 3:
            return SegmentationResult.failed(
                frame, f"left image has shape {image.shape}, expected H×W×3"
            )
        if image.dtype != np.uint8:
            return SegmentationResult.failed(frame, f"left image is {image.dtype}, not uint8")
        if min(image.shape[:2]) < 8:
            return SegmentationResult.failed(frame, f"left image {image.shape[:2]} is too small")
        prediction = self.predict(image)
        classes = len(prediction.peak)
        winner = prediction.winner.ravel()
        counts = np.bincount(winner, minlength=classes)
        sums = np.bincount(winner, weights=prediction.max_probability.ravel(), minlength=classes)
        masks: dict[str, BoolArray] = {}
        confidence: dict[str, float] = {}
        for name, index in self._tissue_index.items():
            masks[name] = prediction.labels == index
            if counts[index]:
                confidence[name] = float(sums[index] / counts[index])
            else:
                confidence[name] = float(1.0 - prediction.peak[index])
        instruments = (None if self._instrument_index is None
                       else prediction.labels == self._instrument_index)
        return SegmentationResult(masks, confidence, frame.stamp, frame.sequence,
                                  instruments=instruments)

    def predict(self, image: UInt8Array) -> BuiltinPrediction:
        """Run the network on an H×W×3 uint8 RGB image (no input checks; see :meth:`segment`)."""
        import torch
        from torch.nn import functional

        self.load()
        info = self._info
        assert info is not None
        height, width = image.shape[:2]
        if (width, height) != info.input_size:
            small = cv2.resize(image, info.input_size, interpolation=cv2.INTER_AREA)
        else:
            small = np.array(image)  # writable: torch does not take read-only arrays
        with torch.inference_mode():
            x = torch.from_numpy(small).to(self._device).permute(2, 0, 1)[None].float()
            x = ((x / 255.0 - self._mean) / self._std).contiguous(
                memory_format=torch.channels_last
            )
            logits = self._model(x)
            probabilities = functional.softmax(logits[0], dim=0)
            max_probability, winner = probabilities.max(dim=0)
            peak = probabilities.flatten(1).max(dim=1).values
            winner_np = winner.to(torch.uint8).cpu().numpy()
            if (width, height) == info.input_size:
                labels = winner_np
            elif self._device.type == "cpu":
                hwc = logits[0].permute(1, 2, 0).contiguous().numpy()
                labels = upsampled_argmax(hwc, winner_np, (width, height))
            else:
                logits = functional.interpolate(
                    logits, size=(height, width), mode="bilinear", align_corners=False
                )
                labels = logits[0].argmax(dim=0).to(torch.uint8).cpu().numpy()
            return BuiltinPrediction(
                labels=labels,
                winner=winner_np,
                max_probability=max_probability.float().cpu().numpy(),
                peak=tuple(float(v) for v in peak.cpu()),
            )


@dataclass(frozen=True)
class BuiltinPrediction:
    """What the network says about one image.

    Attributes:
        labels: H×W uint8 class indices at the image's size (argmax of the bilinearly
            upsampled logits).
        winner: h×w uint8 class indices at the working size.
        max_probability: h×w float32 max-softmax at the working size.
        peak: per class, the largest softmax anywhere in the image.
    """

    labels: UInt8Array
    winner: UInt8Array
    max_probability: np.ndarray
    peak: tuple[float, ...]


def upsampled_argmax(
    logits: np.ndarray, winner: UInt8Array, size: tuple[int, int]
) -> UInt8Array:
    """Argmax of bilinearly upsampled h×w×C ``logits`` at ``size`` (width, height), cheaply.

    Bilinear interpolation is a convex combination of the (up to) four nearest working pixels,
    and a class that wins at all of them wins their combination too. So away from the places
    where ``winner`` (the working-size argmax) changes within a 3×3 neighbourhood, the answer
    is ``winner`` upsampled by nearest neighbour, and only the band along class edges needs
    the interpolated logits. Exactly equal to the full argmax (ties aside), 2–3× cheaper on
    one core than taking the argmax of every upsampled pixel.
    """
    width, height = size
    kernel = np.ones((3, 3), dtype=np.uint8)
    edge = cv2.dilate(winner, kernel) != cv2.erode(winner, kernel)
    labels: UInt8Array = np.asarray(cv2.resize(winner, size, interpolation=cv2.INTER_NEAREST))
    edge_full = np.asarray(cv2.resize(edge.view(np.uint8), size, interpolation=cv2.INTER_NEAREST))
    if not edge_full.any():
        return np.asarray(labels, dtype=np.uint8)
    # OpenCV's bilinear resize uses the same half-pixel convention as torch's
    # ``align_corners=False``.
    upsampled = cv2.resize(logits, size, interpolation=cv2.INTER_LINEAR)
    upsampled = upsampled.reshape(height, width, -1)
    band = edge_full.astype(bool)
    labels[band] = upsampled[band].argmax(axis=1)
    return labels
