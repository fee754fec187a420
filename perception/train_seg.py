"""Training of the builtin segmentation network (:class:`perception.models.CompactUNet`).

Perception imports nothing of ours (DESIGN §2), so this module does not know the digital twin:
it is given a :data:`SampleRenderer` (``seed → [(rgb, label map), …]``). The twin's renderer,
with the augmentation done in the twin itself (seeded anatomy, camera, light and colours;
randomly released attachments; instruments moved to occlude), is
:func:`sim.train_cli.render_twin_scene`, and ``surgex train seg`` wires the two together.

What is here:

* :func:`render_dataset` — call the renderer over a range of seeds, keep the RGB image at the
  working resolution (``INTER_AREA``) and the label map at full resolution as class indices;
* :func:`train` — CPU training on one thread: soft-target cross-entropy (the full-resolution
  one-hot labels area-pooled to the working resolution, so the network learns where an edge
  falls inside a working pixel and bilinear upsampling of its logits places it at full
  resolution) plus a soft Dice term for the small classes, AdamW with a one-cycle schedule,
  light photometric augmentation, best epoch by validation IoU;
* :func:`save_weights` — the ``state_dict`` (``.pt``) beside a JSON of metadata (classes,
  input size, normalisation, seeds, timing, validation IoU, library versions);
* :func:`confusion_iou` — per-class IoU, used by training, the tests and the docs.

Every function that uses torch imports it inside, so importing this module is cheap.
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt

from perception.scene import LABELS, UInt8Array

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

#: (width, height) the network sees: half of the endoscope's 640×512. Measured on one shared CPU
#: core (benchmarks/bench_segmentation.py): 33–39 ms per frame end to end, ≈ 4× that at 640×512.
WORKING_SIZE: tuple[int, int] = (320, 256)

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

IntArray = npt.NDArray[np.int64]


def label_map_to_classes(label_map: npt.ArrayLike) -> UInt8Array:
    """A label map (values of :data:`LABELS`) as model class indices (:data:`MODEL_CLASSES`)."""
    labels = np.asarray(label_map)
    lut = np.zeros(256, dtype=np.uint8)
    for value, index in _LABEL_TO_CLASS.items():
        lut[value] = index
    out: UInt8Array = lut[labels]
    return out


def resize_image(image: UInt8Array, size: tuple[int, int]) -> UInt8Array:
    """RGB image to ``size`` (width, height) as the network expects it (area averaging)."""
    if (image.shape[1], image.shape[0]) == size:
        return np.ascontiguousarray(image)
    out: UInt8Array = np.asarray(cv2.resize(image, size, interpolation=cv2.INTER_AREA))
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


def render_dataset(
    renderer: SampleRenderer,
    seeds: Iterable[int],
    frames: int,
    working_size: tuple[int, int] = WORKING_SIZE,
    progress: Callable[[int, int], None] | None = None,
) -> SegmentationDataset:
    """Render ``frames`` labelled frames from consecutive ``seeds`` (as many as needed)."""
    images: list[UInt8Array] = []
    labels: list[UInt8Array] = []
    origin: list[int] = []
    for seed in seeds:
        if len(images) >= frames:
            break
        for rgb, label_map in renderer(seed):
            if len(images) >= frames:
                break
            images.append(resize_image(np.asarray(rgb, dtype=np.uint8), working_size))
            labels.append(label_map_to_classes(label_map))
            origin.append(seed)
        if progress is not None:
            progress(len(images), frames)
    if len(images) < frames:
        raise ValueError(f"the seeds gave {len(images)} frames, {frames} were asked for")
    return SegmentationDataset(
        np.stack(images), np.stack(labels), np.asarray(origin, dtype=np.int64)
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
class TrainConfig:
    """Hyper-parameters; the defaults are those the shipped weights were trained with."""

    epochs: int = 14
    batch_size: int = 8
    #: random crop (width, height) of the working image per sample, multiples of 8: about half
    #: the pixels, so twice the steps in the same time, and a translation augmentation; the
    #: network is fully convolutional and runs on whole images afterwards. None = no crop.
    crop: tuple[int, int] | None = (224, 176)
    learning_rate: float = 4e-3
    weight_decay: float = 1e-4
    base_channels: int = 16
    #: per-class weight of the cross-entropy (liver bed is ≈ 0.5 % of the pixels)
    class_weights: tuple[float, ...] = (1.0, 1.0, 1.5, 3.0, 1.0)
    dice_weight: float = 0.5
    seed: int = 0
    threads: int = 1
    #: stop after this many optimiser steps (smoke tests); None = all epochs
    max_steps: int | None = None
    #: stop starting new epochs after this much wall time, seconds; None = no limit
    max_seconds: float | None = None


@dataclass
class TrainReport:
    """What :func:`train` did."""

    state_dict: dict[str, Any]
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    steps: int
    epochs_run: int
    best_epoch: int
    seconds: float
    validation_iou: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)


def _normalisation(images: UInt8Array) -> tuple[tuple[float, float, float], ...]:
    sample = images[:: max(1, len(images) // 64)].reshape(-1, 3).astype(np.float64) / 255.0
    mean = sample.mean(axis=0)
    std = np.maximum(sample.std(axis=0), 1e-3)
    return (
        (float(mean[0]), float(mean[1]), float(mean[2])),
        (float(std[0]), float(std[1]), float(std[2])),
    )


def _photometric(batch: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Light augmentation of an N×3×h×w batch in [0, 1]: gain, contrast, gamma, noise, blur."""
    import torch
    from torch.nn import functional

    n = batch.shape[0]

    def uniform(low: float, high: float, *shape: int) -> torch.Tensor:
        return low + (high - low) * torch.rand(n, *shape, generator=generator)

    gain = uniform(0.75, 1.25, 1, 1, 1) * uniform(0.92, 1.08, 3, 1, 1)
    out = batch * gain
    mean = out.mean(dim=(1, 2, 3), keepdim=True)
    out = (out - mean) * uniform(0.8, 1.2, 1, 1, 1) + mean
    out = out.clamp(0.0, 1.0) ** uniform(0.8, 1.25, 1, 1, 1)
    out = out + torch.randn(out.shape, generator=generator) * uniform(0.0, 0.02, 1, 1, 1)
    blur = torch.rand(n, generator=generator) < 0.25
    if bool(blur.any()):
        kernel = torch.tensor([0.25, 0.5, 0.25])
        k2 = (kernel[:, None] * kernel[None, :]).expand(3, 1, 3, 3).contiguous()
        blurred = functional.conv2d(out[blur], k2, padding=1, groups=3)
        out[blur] = blurred
    return out.clamp(0.0, 1.0)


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


def _to_input(images: UInt8Array) -> torch.Tensor:
    import torch

    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0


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

    mean_t = torch.tensor(mean).view(1, 3, 1, 1)
    std_t = torch.tensor(std).view(1, 3, 1, 1)
    parts: list[UInt8Array] = []
    model.eval()
    with torch.inference_mode():
        for start in range(0, len(images), batch_size):
            x = (_to_input(images[start : start + batch_size]) - mean_t) / std_t
            logits = model(x)
            if out_size is not None:
                logits = functional.interpolate(
                    logits, size=(out_size[1], out_size[0]), mode="bilinear", align_corners=False
                )
            parts.append(logits.argmax(dim=1).to(torch.uint8).numpy())
    return np.concatenate(parts)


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
    if len(train_set) == 0:
        raise ValueError("the training set is empty")
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    order_rng = np.random.default_rng(config.seed)
    num_classes = len(MODEL_CLASSES)
    if len(config.class_weights) != num_classes:
        raise ValueError(f"class_weights needs {num_classes} values")
    if train_set.labels.shape[1] % train_set.images.shape[1] or (
        train_set.labels.shape[2] % train_set.images.shape[2]
    ):
        raise ValueError("the label resolution must be a whole multiple of the image's")
    mean, std = _normalisation(train_set.images)
    mean_t = torch.tensor(mean).view(1, 3, 1, 1)
    std_t = torch.tensor(std).view(1, 3, 1, 1)
    weights = torch.tensor(config.class_weights)

    model = CompactUNet(num_classes, config.base_channels)
    optimiser = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    steps_per_epoch = math.ceil(len(train_set) / config.batch_size)
    total_steps = max(1, steps_per_epoch * config.epochs)
    if config.max_steps is not None:
        total_steps = min(total_steps, config.max_steps)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=config.learning_rate, total_steps=total_steps, pct_start=0.15
    )
    started = time.perf_counter()
    steps = 0
    best_score = -math.inf
    best_state: dict[str, Any] = {}
    best_epoch = 0
    best_iou: dict[str, float] = {}
    history: list[dict[str, float]] = []
    epochs_run = 0
    for epoch in range(1, config.epochs + 1):
        model.train()
        order = order_rng.permutation(len(train_set))
        running = 0.0
        batches = 0
        for start in range(0, len(order), config.batch_size):
            if steps >= total_steps:
                break
            index = np.sort(order[start : start + config.batch_size])
            images, labels, crop_size = _crop(train_set, index, config.crop, order_rng)
            x = _photometric(_to_input(images), generator)
            x = (x - mean_t) / std_t
            targets = _soft_targets(labels, crop_size, num_classes)
            loss = _loss(model(x), targets, weights, config.dice_weight)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            optimiser.step()
            schedule.step()
            steps += 1
            running += float(loss.detach())
            batches += 1
        epochs_run = epoch
        record: dict[str, float] = {
            "epoch": float(epoch),
            "loss": running / max(batches, 1),
            "seconds": time.perf_counter() - started,
        }
        if validation_set is not None and len(validation_set) > 0:
            iou = evaluate(model, validation_set, mean, std)
            record.update({f"iou_{k}": v for k, v in iou.items()})
            score = _score(iou)
        else:
            iou, score = {}, float(epoch)  # no validation: keep the last epoch
        history.append(record)
        if log is not None:
            shown = " ".join(f"{k}={v:.3f}" for k, v in record.items() if k != "epoch")
            log(f"epoch {epoch}/{config.epochs} {shown}")
        if score >= best_score:
            best_score, best_epoch, best_iou = score, epoch, iou
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        out_of_time = (
            config.max_seconds is not None
            and time.perf_counter() - started > config.max_seconds
        )
        if steps >= total_steps or out_of_time:
            break
    return TrainReport(
        state_dict=best_state,
        mean=mean,
        std=std,
        steps=steps,
        epochs_run=epochs_run,
        best_epoch=best_epoch,
        seconds=time.perf_counter() - started,
        validation_iou=best_iou,
        history=history,
    )


def save_weights(
    report: TrainReport,
    path: str | Path,
    config: TrainConfig,
    provenance: Mapping[str, Any],
    working_size: tuple[int, int] = WORKING_SIZE,
) -> tuple[Path, Path]:
    """Write ``path`` (the state_dict) and ``path`` with ``.json`` (metadata); return both."""
    import torch

    weights = Path(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    torch.save(report.state_dict, weights)
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    metadata = {
        "format": 1,
        "architecture": "CompactUNet",
        "base_channels": config.base_channels,
        "classes": list(MODEL_CLASSES),
        "input_size": list(working_size),
        "input_layout": "RGB, resized with cv2.INTER_AREA, x/255 then (x - mean) / std",
        "normalisation": {"mean": list(report.mean), "std": list(report.std)},
        "weights_sha256": digest,
        "training": {
            **dict(provenance),
            "epochs": config.epochs,
            "epochs_run": report.epochs_run,
            "best_epoch": report.best_epoch,
            "steps": report.steps,
            "batch_size": config.batch_size,
            "crop": None if config.crop is None else list(config.crop),
            "learning_rate": config.learning_rate,
            "class_weights": list(config.class_weights),
            "dice_weight": config.dice_weight,
            "seed": config.seed,
            "threads": config.threads,
            "seconds": round(report.seconds, 1),
            "validation_iou": {k: round(v, 4) for k, v in report.validation_iou.items()},
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
    }
    meta_path = weights.with_suffix(".json")
    meta_path.write_text(json.dumps(metadata, indent=2) + "\n")
    return weights, meta_path
