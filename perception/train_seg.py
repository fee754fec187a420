"""Training of the builtin segmentation network (:class:`perception.models.CompactUNet`).

Perception imports nothing of ours (DESIGN §2), so this module does not know the digital twin:
it is given a :data:`SampleRenderer` (``seed → [(rgb, label map), …]``). The twin's renderer,
with the augmentation done in the twin itself (seeded anatomy, camera, light and colours;
randomly released attachments; instruments moved to occlude), is
:func:`sim.train_cli.render_twin_scene`, and ``surgex train seg`` wires the two together.

What is here:

* :func:`render_dataset` — call the renderer over a range of seeds, keep the RGB image at the
  working resolution (``INTER_AREA``) and the label map at full resolution as class indices;
* :func:`train` — the shared loop (:func:`perception.training.fit`: one CPU thread, AdamW with
  a one-cycle schedule, light photometric augmentation) with soft-target cross-entropy (the
  full-resolution one-hot labels area-pooled to the working resolution, so the network learns
  where an edge falls inside a working pixel and bilinear upsampling of its logits places it
  at full resolution) plus a soft Dice term for the small classes, best epoch by validation
  IoU;
* :func:`save_weights` — the ``state_dict`` (``.pt``) beside a JSON of metadata (classes,
  input size, normalisation, seeds, timing, validation IoU, library versions);
* :func:`confusion_iou` — per-class IoU, used by training, the tests and the docs.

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

from perception.scene import LABELS, UInt8Array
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
    "MODEL_CLASSES",
    "WORKING_SIZE",
    "SampleRenderer",
    "SegmentationDataset",
    "TrainConfig",
    "TrainReport",
    "confusion_iou",
    "label_map_to_classes",
    "render_dataset",
    "save_weights",
    "train",
]

#: Classes the network predicts, in output-channel order. Instruments get a class of their own
#: (both tools): the dark shafts and metal clevises otherwise have to be learnt as
#: "background", which is mostly black void, and an explicit class keeps the liver mask from
#: swallowing the instrument where a tool crosses the liver.
MODEL_CLASSES: tuple[str, ...] = ("background", "liver", "gallbladder", "liver_bed", "instrument")

#: Label value (perception.scene.LABELS) → model class index.
_LABEL_TO_CLASS: Mapping[int, int] = {
    LABELS["background"]: 0,
    LABELS["liver"]: 1,
    LABELS["gallbladder"]: 2,
    LABELS["liver_bed"]: 3,
    LABELS["fbf"]: 4,
    LABELS["pch"]: 4,
}

#: seed → the frames rendered for it, each (H×W×3 uint8 RGB, H×W uint8 label map of LABELS).
SampleRenderer = Callable[[int], Sequence[tuple[UInt8Array, UInt8Array]]]


def label_map_to_classes(label_map: npt.ArrayLike) -> UInt8Array:
    """A label map (values of :data:`LABELS`) as model class indices (:data:`MODEL_CLASSES`)."""
    labels = np.asarray(label_map)
    lut = np.zeros(256, dtype=np.uint8)
    for value, index in _LABEL_TO_CLASS.items():
        lut[value] = index
    out: UInt8Array = lut[labels]
    return out


@dataclass
class SegmentationDataset:
    """Images at the working resolution and labels at full resolution.

    Attributes:
        images: N×h×w×3 uint8 RGB at :data:`WORKING_SIZE`.
        labels: N×H×W uint8 class indices (:data:`MODEL_CLASSES`) at the render resolution.
        seeds: N, the twin seed each frame came from.
    """

    images: UInt8Array
    labels: UInt8Array
    seeds: IntArray

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def save(self, path: str | Path) -> None:
        np.savez(Path(path), images=self.images, labels=self.labels, seeds=self.seeds)

    @classmethod
    def load(cls, path: str | Path) -> SegmentationDataset:
        with np.load(Path(path)) as data:
            return cls(data["images"], data["labels"], data["seeds"])

    def head(self, n: int) -> SegmentationDataset:
        return SegmentationDataset(self.images[:n], self.labels[:n], self.seeds[:n])

    def concatenate(self, other: SegmentationDataset) -> SegmentationDataset:
        if other.images.shape[1:] != self.images.shape[1:] or (
            other.labels.shape[1:] != self.labels.shape[1:]
        ):
            raise ValueError(f"frame sizes differ: {self.images.shape[1:]} / "
                             f"{self.labels.shape[1:]} and {other.images.shape[1:]} / "
                             f"{other.labels.shape[1:]}")
        return SegmentationDataset(np.concatenate([self.images, other.images]),
                                   np.concatenate([self.labels, other.labels]),
                                   np.concatenate([self.seeds, other.seeds]))


def render_dataset(
    renderer: SampleRenderer,
    seeds: Iterable[int],
    frames: int,
    working_size: tuple[int, int] = WORKING_SIZE,
    progress: Callable[[int, int], None] | None = None,
) -> SegmentationDataset:
    """Render ``frames`` labelled frames from consecutive ``seeds`` (as many as needed)."""

    def convert(frame: tuple[UInt8Array, UInt8Array]) -> tuple[UInt8Array, UInt8Array]:
        rgb, label_map = frame
        return (
            resize_image(np.asarray(rgb, dtype=np.uint8), working_size),
            label_map_to_classes(label_map),
        )

    items, origin = render_frames(renderer, seeds, frames, convert, progress)
    return SegmentationDataset(
        np.stack([image for image, _ in items]),
        np.stack([labels for _, labels in items]),
        np.asarray(origin, dtype=np.int64),
    )


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------


def confusion(
    predicted: npt.ArrayLike, truth: npt.ArrayLike, num_classes: int
) -> IntArray:
    """num_classes × num_classes pixel counts, rows = truth, columns = prediction."""
    p = np.asarray(predicted, dtype=np.int64).ravel()
    t = np.asarray(truth, dtype=np.int64).ravel()
    counts = np.bincount(t * num_classes + p, minlength=num_classes * num_classes)
    out: IntArray = counts.reshape(num_classes, num_classes)
    return out


def confusion_iou(matrix: IntArray, classes: Sequence[str] = MODEL_CLASSES) -> dict[str, float]:
    """IoU per class from a confusion matrix; NaN for a class absent from truth and prediction."""
    tp = np.diag(matrix).astype(np.float64)
    union = matrix.sum(axis=0) + matrix.sum(axis=1) - tp
    return {
        name: float(tp[i] / union[i]) if union[i] > 0 else math.nan
        for i, name in enumerate(classes)
    }


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainConfig(LoopConfig):
    """Hyper-parameters; the defaults are those the shipped weights were trained with."""

    epochs: int = 14
    #: per-class weight of the cross-entropy (liver bed is ≈ 0.5 % of the pixels)
    class_weights: tuple[float, ...] = (1.0, 1.0, 1.5, 3.0, 1.0)
    dice_weight: float = 0.5


@dataclass
class TrainReport(TrainedModel):
    """What :func:`train` did."""

    validation_iou: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)


def _soft_targets(labels: UInt8Array, size: tuple[int, int], num_classes: int) -> torch.Tensor:
    """Full-resolution class indices → N×C×h×w class fractions of each working pixel."""
    import torch
    from torch.nn import functional

    one_hot = functional.one_hot(torch.from_numpy(labels.astype(np.int64)), num_classes)
    one_hot = one_hot.permute(0, 3, 1, 2).float()
    if one_hot.shape[-1] == size[0] and one_hot.shape[-2] == size[1]:
        return one_hot
    return functional.interpolate(one_hot, size=(size[1], size[0]), mode="area")


def _crop(
    data: SegmentationDataset,
    index: IntArray,
    crop: tuple[int, int] | None,
    rng: np.random.Generator,
) -> tuple[UInt8Array, UInt8Array, tuple[int, int]]:
    """The samples ``index``, each cut to a random ``crop`` (labels cut at the same place)."""
    height, width = data.images.shape[1:3]
    if crop is None or (crop[0] >= width and crop[1] >= height):
        return data.images[index], data.labels[index], (width, height)
    cw, ch = min(crop[0], width), min(crop[1], height)
    scale_y = data.labels.shape[1] // height
    scale_x = data.labels.shape[2] // width
    images = np.empty((len(index), ch, cw, 3), dtype=np.uint8)
    labels = np.empty((len(index), ch * scale_y, cw * scale_x), dtype=np.uint8)
    for i, k in enumerate(index):
        x0 = int(rng.integers(0, width - cw + 1))
        y0 = int(rng.integers(0, height - ch + 1))
        images[i] = data.images[k, y0 : y0 + ch, x0 : x0 + cw]
        labels[i] = data.labels[
            k, y0 * scale_y : (y0 + ch) * scale_y, x0 * scale_x : (x0 + cw) * scale_x
        ]
    return images, labels, (cw, ch)


def _loss(
    logits: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor, dice_weight: float
) -> torch.Tensor:
    from torch.nn import functional

    log_p = functional.log_softmax(logits, dim=1)
    pixel_weight = (targets * weights[None, :, None, None]).sum(dim=1)
    ce = -(targets * log_p).sum(dim=1) * pixel_weight
    loss = ce.sum() / pixel_weight.sum()
    if dice_weight > 0:
        p = log_p.exp()
        dims = (0, 2, 3)
        inter = (p * targets).sum(dim=dims)
        total = p.sum(dim=dims) + targets.sum(dim=dims)
        dice = 1.0 - (2.0 * inter + 1.0) / (total + 1.0)
        # tissue classes only: liver, gallbladder, liver bed
        loss = loss + dice_weight * dice[1:4].mean()
    return loss


def predict_classes(
    model: torch.nn.Module,
    images: UInt8Array,
    mean: Sequence[float],
    std: Sequence[float],
    out_size: tuple[int, int] | None = None,
    batch_size: int = 8,
) -> UInt8Array:
    """Class indices for working-resolution images, upsampled (bilinear logits) to ``out_size``."""
    import torch
    from torch.nn import functional

    def classes(logits: torch.Tensor) -> UInt8Array:
        if out_size is not None:
            logits = functional.interpolate(
                logits, size=(out_size[1], out_size[0]), mode="bilinear", align_corners=False
            )
        out: UInt8Array = logits.argmax(dim=1).to(torch.uint8).numpy()
        return out

    return predict(model, images, mean, std, classes, batch_size)


def evaluate(
    model: torch.nn.Module,
    dataset: SegmentationDataset,
    mean: Sequence[float],
    std: Sequence[float],
) -> dict[str, float]:
    """Per-class IoU over the whole dataset, at the labels' (full) resolution."""
    height, width = dataset.labels.shape[1:]
    matrix = np.zeros((len(MODEL_CLASSES), len(MODEL_CLASSES)), dtype=np.int64)
    for start in range(0, len(dataset), 8):
        predicted = predict_classes(
            model, dataset.images[start : start + 8], mean, std, out_size=(width, height)
        )
        matrix += confusion(predicted, dataset.labels[start : start + 8], len(MODEL_CLASSES))
    return confusion_iou(matrix)


def _score(iou: Mapping[str, float]) -> float:
    """Model selection: the tissue classes' IoU, each measured against its bar."""
    bars = {"liver": 0.85, "gallbladder": 0.90, "liver_bed": 0.75}
    return min(
        (iou[name] if math.isfinite(iou[name]) else 0.0) - bar for name, bar in bars.items()
    )


def _validator(
    data: SegmentationDataset,
) -> Callable[[torch.nn.Module, Sequence[float], Sequence[float]], Validation[dict[str, float]]]:
    """Per-epoch validation for :func:`perception.training.fit`: IoU on ``data``."""

    def validate(
        model: torch.nn.Module, mean: Sequence[float], std: Sequence[float]
    ) -> Validation[dict[str, float]]:
        iou = evaluate(model, data, mean, std)
        return Validation({f"iou_{k}": v for k, v in iou.items()}, _score(iou), iou)

    return validate


def train(
    train_set: SegmentationDataset,
    validation_set: SegmentationDataset | None = None,
    config: TrainConfig | None = None,
    log: Callable[[str], None] | None = None,
) -> TrainReport:
    """Train a :class:`CompactUNet` on ``train_set``; keep the epoch best on ``validation_set``."""
    import torch

    from perception.models.unet import CompactUNet

    config = config or TrainConfig()
    num_classes = len(MODEL_CLASSES)
    if len(config.class_weights) != num_classes:
        raise ValueError(f"class_weights needs {num_classes} values")
    if train_set.labels.shape[1] % train_set.images.shape[1] or (
        train_set.labels.shape[2] % train_set.images.shape[2]
    ):
        raise ValueError("the label resolution must be a whole multiple of the image's")
    weights = torch.tensor(config.class_weights)

    def sample(index: IntArray, rng: np.random.Generator) -> tuple[UInt8Array, torch.Tensor]:
        images, labels, crop_size = _crop(train_set, index, config.crop, rng)
        return images, _soft_targets(labels, crop_size, num_classes)

    def loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        return _loss(logits, targets, weights, config.dice_weight)

    result = fit(
        train_set.images,
        config,
        lambda: CompactUNet(num_classes, config.base_channels),
        sample,
        loss,
        _validator(validation_set) if validation_set is not None and len(validation_set) else None,
        log,
    )
    return TrainReport(
        state_dict=result.state_dict,
        mean=result.mean,
        std=result.std,
        steps=result.steps,
        epochs_run=result.epochs_run,
        best_epoch=result.best_epoch,
        seconds=result.seconds,
        validation_iou={} if result.best is None else result.best,
        history=result.history,
    )


def save_weights(
    report: TrainReport,
    path: str | Path,
    config: TrainConfig,
    provenance: Mapping[str, Any],
    working_size: tuple[int, int] = WORKING_SIZE,
) -> tuple[Path, Path]:
    """Write ``path`` (the state_dict) and ``path`` with ``.json`` (metadata); return both."""
    return save_training(
        report,
        path,
        config,
        provenance,
        description={
            "architecture": "CompactUNet",
            "base_channels": config.base_channels,
            "classes": list(MODEL_CLASSES),
            "input_size": list(working_size),
        },
        hyper_parameters={
            "class_weights": list(config.class_weights),
            "dice_weight": config.dice_weight,
        },
        validation={
            "validation_iou": {k: round(v, 4) for k, v in report.validation_iou.items()},
        },
    )
