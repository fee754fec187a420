"""Training of the builtin keypoint network (:class:`perception.models.heatmap.KeypointHeatmapNet`).

As :mod:`perception.train_seg`, this module does not know the digital twin (perception imports
nothing of ours): it is given a :data:`KeypointRenderer` (``seed → [(rgb, keypoints), …]``,
the keypoints per instrument in :data:`~perception.scene.KEYPOINTS` order, NaN where the camera
does not see them). ``surgex train kpt`` (:mod:`sim.train_kpt_cli`) hands it the twin's
renderer. The training loop, the photometric augmentation, the input conversion and the
normalisation are shared with the segmentation (:mod:`perception.training`).

What is here:

* :func:`render_dataset` — images at the working resolution (``INTER_AREA``), keypoints in
  full-resolution pixel-centre coordinates as one (13, 2) array per frame (FBF then PCH);
* :func:`heatmap_targets` — Gaussian maps (σ = 1 heatmap pixel) at the heatmap resolution,
  zero for a keypoint not seen;
* :func:`train` — the shared loop (:func:`perception.training.fit`: one CPU thread, AdamW with
  a one-cycle schedule) with quality focal loss (binary cross-entropy against the soft
  Gaussian target, modulated by ``|target − p|²``, normalised by the visible keypoints),
  random crops whose offsets are multiples of 8 (the network's translation step), best epoch
  on the validation set;
* :func:`evaluate_keypoints` — per-keypoint pixel errors, detections and false detections;
* :func:`save_weights` — ``state_dict`` + JSON metadata.

Every function that uses torch imports it inside, so importing this module is cheap.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from perception.scene import KEYPOINTS, FloatArray, Instrument, UInt8Array
from perception.training import (
    WORKING_SIZE,
    IntArray,
    LoopConfig,
    TrainedModel,
    Validation,
    fit,
    predict,
    render_frames,
    resize_image,
    save_training,
)

if TYPE_CHECKING:
    import torch

__all__ = [
    "KEYPOINT_CHANNELS",
    "KeypointDataset",
    "KeypointEvaluation",
    "KeypointRenderer",
    "KeypointTrainConfig",
    "KeypointTrainReport",
    "evaluate_keypoints",
    "heatmap_targets",
    "predict_heatmaps",
    "render_dataset",
    "save_weights",
    "stack_keypoints",
    "train",
]

#: Output channels in order: (instrument value, keypoint name), FBF's 5 then PCH's 8.
KEYPOINT_CHANNELS: tuple[tuple[str, str], ...] = tuple(
    (instrument.value, name) for instrument in Instrument for name in KEYPOINTS[instrument]
)

#: seed → frames: (H×W×3 uint8 RGB, instrument value → (K, 2) pixels, NaN where not seen).
KeypointRenderer = Callable[[int], Sequence[tuple[UInt8Array, Mapping[str, FloatArray]]]]


def stack_keypoints(keypoints: Mapping[str, npt.ArrayLike]) -> FloatArray:
    """Per-instrument (K, 2) arrays as one (13, 2) array in :data:`KEYPOINT_CHANNELS` order."""
    rows = []
    for instrument in Instrument:
        k = len(KEYPOINTS[instrument])
        uv = keypoints.get(instrument.value)
        array = np.full((k, 2), np.nan) if uv is None else np.asarray(uv, dtype=np.float64)
        if array.shape != (k, 2):
            raise ValueError(f"{instrument.value} keypoints must be ({k}, 2), got {array.shape}")
        rows.append(array)
    out: FloatArray = np.concatenate(rows)
    return out


@dataclass
class KeypointDataset:
    """Images at the working resolution and keypoints at the render resolution.

    Attributes:
        images: N×h×w×3 uint8 RGB at :data:`~perception.training.WORKING_SIZE`.
        keypoints: N×13×2 pixel-centre coordinates in the full-resolution image, NaN where the
            camera does not see the keypoint.
        image_size: (width, height) of the full-resolution image.
        seeds: N, the twin seed each frame came from.
    """

    images: UInt8Array
    keypoints: FloatArray
    image_size: tuple[int, int]
    seeds: IntArray

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def save(self, path: str | Path) -> None:
        np.savez(Path(path), images=self.images, keypoints=self.keypoints,
                 image_size=np.asarray(self.image_size), seeds=self.seeds)

    @classmethod
    def load(cls, path: str | Path) -> KeypointDataset:
        with np.load(Path(path)) as data:
            width, height = (int(v) for v in data["image_size"])
            return cls(data["images"], data["keypoints"], (width, height), data["seeds"])

    def head(self, n: int) -> KeypointDataset:
        return KeypointDataset(self.images[:n], self.keypoints[:n], self.image_size,
                               self.seeds[:n])

    def concatenate(self, other: KeypointDataset) -> KeypointDataset:
        if other.image_size != self.image_size:
            raise ValueError(f"image sizes differ: {self.image_size} and {other.image_size}")
        return KeypointDataset(np.concatenate([self.images, other.images]),
                               np.concatenate([self.keypoints, other.keypoints]),
                               self.image_size, np.concatenate([self.seeds, other.seeds]))


def render_dataset(
    renderer: KeypointRenderer,
    seeds: Iterable[int],
    frames: int,
    working_size: tuple[int, int] = WORKING_SIZE,
    progress: Callable[[int, int], None] | None = None,
) -> KeypointDataset:
    """Render ``frames`` frames from consecutive ``seeds`` (as many as needed)."""
    size: tuple[int, int] | None = None

    def convert(
        frame: tuple[UInt8Array, Mapping[str, FloatArray]],
    ) -> tuple[UInt8Array, FloatArray]:
        # The keypoints are in full-resolution pixels, so every frame must share one size.
        nonlocal size
        rgb = np.asarray(frame[0], dtype=np.uint8)
        frame_size = (int(rgb.shape[1]), int(rgb.shape[0]))
        if size is not None and frame_size != size:
            raise ValueError(f"frame of size {frame_size} among frames of {size}")
        size = frame_size
        return resize_image(rgb, working_size), stack_keypoints(frame[1])

    items, origin = render_frames(renderer, seeds, frames, convert, progress)
    if size is None:  # no frame asked for: no size to describe the keypoints with
        raise ValueError(f"the seeds gave {len(items)} frames, {frames} were asked for")
    return KeypointDataset(np.stack([image for image, _ in items]),
                           np.stack([points for _, points in items]), size,
                           np.asarray(origin, dtype=np.int64))


# --------------------------------------------------------------------------------------------
# Targets and loss
# --------------------------------------------------------------------------------------------


def heatmap_targets(centres: FloatArray, size: tuple[int, int], sigma: float) -> torch.Tensor:
    """N×K×h×w Gaussians around ``centres`` (N×K×2 heatmap pixels; NaN → an all-zero map)."""
    import torch

    width, height = size
    c = torch.from_numpy(np.nan_to_num(centres, nan=-1e4)).float()
    seen = torch.from_numpy(np.isfinite(centres).all(axis=-1)).float()
    xs = torch.arange(width, dtype=torch.float32)
    ys = torch.arange(height, dtype=torch.float32)
    gx = torch.exp(-((xs - c[..., 0:1]) ** 2) / (2 * sigma**2))
    gy = torch.exp(-((ys - c[..., 1:2]) ** 2) / (2 * sigma**2))
    out: torch.Tensor = gy[..., :, None] * gx[..., None, :] * seen[..., None, None]
    return out


def _quality_focal_loss(logits: torch.Tensor, targets: torch.Tensor,
                        visible: float) -> torch.Tensor:
    from torch.nn import functional

    p = logits.sigmoid()
    bce = functional.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    loss: torch.Tensor = (bce * (targets - p).abs().pow(2)).sum() / max(visible, 1.0)
    return loss


# --------------------------------------------------------------------------------------------
# Prediction and metrics
# --------------------------------------------------------------------------------------------


def predict_heatmaps(
    model: torch.nn.Module,
    images: UInt8Array,
    mean: Sequence[float],
    std: Sequence[float],
    batch_size: int = 8,
) -> npt.NDArray[np.float32]:
    """N×K×h×w probabilities (sigmoid) for working-resolution images."""

    def probabilities(logits: torch.Tensor) -> npt.NDArray[np.float32]:
        out: npt.NDArray[np.float32] = logits.sigmoid().numpy()
        return out

    return predict(model, images, mean, std, probabilities, batch_size)


@dataclass(frozen=True)
class KeypointEvaluation:
    """Keypoints decoded at one threshold against the truth, per channel.

    Attributes:
        errors: per channel, pixel errors (full resolution) of the seen keypoints detected.
        seen: per channel, frames where the camera sees it.
        detected: per channel, seen and detected.
        false_detections: per channel, detected though not seen.
        unseen: per channel, frames where the camera does not see it.
    """

    errors: tuple[FloatArray, ...]
    seen: tuple[int, ...]
    detected: tuple[int, ...]
    false_detections: tuple[int, ...]
    unseen: tuple[int, ...]

    def median_errors(self) -> dict[str, float]:
        return {f"{i}.{n}": float(np.median(e)) if e.size else math.nan
                for (i, n), e in zip(KEYPOINT_CHANNELS, self.errors, strict=True)}

    def pck(self, radius: float) -> float:
        """Seen keypoints detected within ``radius`` pixels, over all seen keypoints."""
        within = sum(int((e <= radius).sum()) for e in self.errors)
        return within / max(sum(self.seen), 1)

    def false_rate(self) -> float:
        return sum(self.false_detections) / max(sum(self.unseen), 1)

    def summary(self) -> dict[str, float]:
        every = np.concatenate(self.errors) if any(e.size for e in self.errors) else np.zeros(0)
        return {
            "median_px": float(np.median(every)) if every.size else math.nan,
            "recall": sum(self.detected) / max(sum(self.seen), 1),
            "pck3": self.pck(3.0),
            "false_rate": self.false_rate(),
        }


def evaluate_keypoints(
    heatmaps: npt.NDArray[np.float32],
    truth: FloatArray,
    image_size: tuple[int, int],
    threshold: float,
) -> KeypointEvaluation:
    """Decode N×K×h×w ``heatmaps`` and compare with N×K×2 ``truth`` (full-resolution pixels)."""
    from perception.models.heatmap import decode_heatmaps, heatmap_to_image

    k = heatmaps.shape[1]
    size = (int(heatmaps.shape[3]), int(heatmaps.shape[2]))
    errors: list[list[float]] = [[] for _ in range(k)]
    seen = [0] * k
    detected = [0] * k
    false = [0] * k
    unseen = [0] * k
    for maps, points in zip(heatmaps, truth, strict=True):
        peaks = decode_heatmaps(maps, threshold)
        uv = heatmap_to_image(peaks.xy, image_size, size)
        found = np.asarray(np.isfinite(uv).all(axis=1), dtype=bool)
        visible = np.asarray(np.isfinite(points).all(axis=1), dtype=bool)
        for j in range(k):
            if visible[j]:
                seen[j] += 1
                if found[j]:
                    detected[j] += 1
                    errors[j].append(float(np.linalg.norm(uv[j] - points[j])))
            else:
                unseen[j] += 1
                false[j] += int(found[j])
    return KeypointEvaluation(tuple(np.asarray(e) for e in errors), tuple(seen),
                              tuple(detected), tuple(false), tuple(unseen))


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KeypointTrainConfig(LoopConfig):
    """Hyper-parameters; the defaults are those the shipped weights were trained with."""

    epochs: int = 12
    #: σ of the target Gaussians, heatmap pixels
    sigma: float = 1.0
    #: peak probability below which a keypoint is not reported (validation and metadata)
    threshold: float = 0.3


@dataclass
class KeypointTrainReport(TrainedModel):
    """What :func:`train` did."""

    validation: dict[str, float]
    validation_median_px: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)


def _crop(
    data: KeypointDataset,
    index: IntArray,
    crop: tuple[int, int] | None,
    rng: np.random.Generator,
) -> tuple[UInt8Array, FloatArray]:
    """Images ``index`` cut to ``crop`` at offsets that are multiples of 8, and their keypoints
    in the crops' working-pixel coordinates."""
    height, width = data.images.shape[1:3]
    scale = np.array([width / data.image_size[0], height / data.image_size[1]])
    points = (data.keypoints[index] + 0.5) * scale - 0.5  # working pixels
    if crop is None or (crop[0] >= width and crop[1] >= height):
        return data.images[index], points
    cw, ch = min(crop[0], width), min(crop[1], height)
    images = np.empty((len(index), ch, cw, 3), dtype=np.uint8)
    for i, k in enumerate(index):
        x0 = 8 * int(rng.integers(0, (width - cw) // 8 + 1))
        y0 = 8 * int(rng.integers(0, (height - ch) // 8 + 1))
        images[i] = data.images[k, y0 : y0 + ch, x0 : x0 + cw]
        points[i] -= (x0, y0)
        outside = (points[i, :, 0] < -0.5) | (points[i, :, 0] > cw - 0.5)
        outside |= (points[i, :, 1] < -0.5) | (points[i, :, 1] > ch - 0.5)
        points[i, outside] = np.nan
    return images, points


def _score(summary: Mapping[str, float]) -> float:
    """Model selection: seen keypoints within 3 px, less the rate of false detections."""
    return summary["pck3"] - summary["false_rate"]


#: the best epoch's validation: the summary, and the median error per keypoint
_Detail = tuple[dict[str, float], dict[str, float]]


def _validator(
    data: KeypointDataset, threshold: float
) -> Callable[[torch.nn.Module, Sequence[float], Sequence[float]], Validation[_Detail]]:
    """Per-epoch validation for :func:`perception.training.fit`: keypoints decoded on ``data``."""

    def validate(
        model: torch.nn.Module, mean: Sequence[float], std: Sequence[float]
    ) -> Validation[_Detail]:
        heatmaps = predict_heatmaps(model, data.images, mean, std)
        evaluation = evaluate_keypoints(heatmaps, data.keypoints, data.image_size, threshold)
        summary = evaluation.summary()
        return Validation(summary, _score(summary), (summary, evaluation.median_errors()))

    return validate


def train(
    train_set: KeypointDataset,
    validation_set: KeypointDataset | None = None,
    config: KeypointTrainConfig | None = None,
    log: Callable[[str], None] | None = None,
) -> KeypointTrainReport:
    """Train a :class:`KeypointHeatmapNet` on ``train_set``; keep the epoch best on validation."""
    from perception.models.heatmap import HEATMAP_STRIDE, KeypointHeatmapNet

    config = config or KeypointTrainConfig()

    def sample(
        index: IntArray, rng: np.random.Generator
    ) -> tuple[UInt8Array, tuple[torch.Tensor, float]]:
        images, points = _crop(train_set, index, config.crop, rng)
        size = (images.shape[2] // HEATMAP_STRIDE, images.shape[1] // HEATMAP_STRIDE)
        centres = (points + 0.5) / HEATMAP_STRIDE - 0.5
        visible = float(np.isfinite(centres).all(axis=-1).sum())
        return images, (heatmap_targets(centres, size, config.sigma), visible)

    def loss(logits: torch.Tensor, targets: tuple[torch.Tensor, float]) -> torch.Tensor:
        return _quality_focal_loss(logits, *targets)

    result = fit(
        train_set.images,
        config,
        lambda: KeypointHeatmapNet(len(KEYPOINT_CHANNELS), config.base_channels),
        sample,
        loss,
        (_validator(validation_set, config.threshold)
         if validation_set is not None and len(validation_set) else None),
        log,
    )
    summary, medians = ({}, {}) if result.best is None else result.best
    return KeypointTrainReport(
        state_dict=result.state_dict,
        mean=result.mean,
        std=result.std,
        steps=result.steps,
        epochs_run=result.epochs_run,
        best_epoch=result.best_epoch,
        seconds=result.seconds,
        validation=summary,
        validation_median_px=medians,
        history=result.history,
    )


def save_weights(
    report: KeypointTrainReport,
    path: str | Path,
    config: KeypointTrainConfig,
    provenance: Mapping[str, Any],
    working_size: tuple[int, int] = WORKING_SIZE,
) -> tuple[Path, Path]:
    """Write ``path`` (the state_dict) and ``path`` with ``.json`` (metadata); return both."""
    from perception.models.heatmap import HEATMAP_STRIDE

    def rounded(values: Mapping[str, float]) -> dict[str, float | None]:
        return {k: None if math.isnan(v) else round(v, 4) for k, v in values.items()}

    return save_training(
        report,
        path,
        config,
        provenance,
        description={
            "architecture": "KeypointHeatmapNet",
            "base_channels": config.base_channels,
            "keypoints": {
                instrument.value: list(KEYPOINTS[instrument]) for instrument in Instrument
            },
            "input_size": list(working_size),
            "heatmap_stride": HEATMAP_STRIDE,
            "threshold": config.threshold,
        },
        hyper_parameters={"sigma": config.sigma},
        validation={
            "validation": rounded(report.validation),
            "validation_median_px": rounded(report.validation_median_px),
        },
    )
