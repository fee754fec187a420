"""The training loop and data plumbing the builtin networks share.

:mod:`perception.train_seg` (segmentation) and :mod:`perception.train_kpt` (keypoints) differ in
their model, their targets, their loss and how they judge an epoch; the rest is here, so that
both are trained by the same steps:

* :func:`render_frames` — call a renderer over consecutive seeds until enough frames;
* :func:`fit` — one-thread CPU training: seeding, normalisation from the training images,
  AdamW with a one-cycle schedule, shuffled batches, light photometric augmentation, an
  optional validation after each epoch, the best epoch's weights kept, step and time limits;
* :func:`predict` — batched inference on working-resolution images;
* :func:`save_training` — the ``state_dict`` (``.pt``) beside a JSON of metadata.

Like the modules that use it, it imports torch only inside its functions, so importing it is
cheap (the perception package must stay importable without torch).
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
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import cv2
import numpy as np
import numpy.typing as npt

from perception.scene import UInt8Array

if TYPE_CHECKING:
    import torch

__all__ = [
    "INPUT_LAYOUT",
    "WORKING_SIZE",
    "FitResult",
    "LoopConfig",
    "TrainedModel",
    "Validation",
    "fit",
    "normalisation",
    "photometric",
    "predict",
    "render_frames",
    "resize_image",
    "save_training",
    "to_input",
]

#: (width, height) the networks see: half of the endoscope's 640×512. Measured on one shared CPU
#: core (benchmarks/bench_segmentation.py): 33–39 ms per segmentation frame end to end, ≈ 4×
#: that at 640×512.
WORKING_SIZE: tuple[int, int] = (320, 256)

#: How an image becomes the network's input; written into the metadata for the loaders.
INPUT_LAYOUT = "RGB, resized with cv2.INTER_AREA, x/255 then (x - mean) / std"

IntArray = npt.NDArray[np.int64]
Stats = tuple[float, float, float]

FrameT = TypeVar("FrameT")
ItemT = TypeVar("ItemT")
BatchT = TypeVar("BatchT")
DetailT = TypeVar("DetailT")
ScalarT = TypeVar("ScalarT", bound=np.generic)


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------


def resize_image(image: UInt8Array, size: tuple[int, int]) -> UInt8Array:
    """RGB image to ``size`` (width, height) as the network expects it (area averaging)."""
    if (image.shape[1], image.shape[0]) == size:
        return np.ascontiguousarray(image)
    out: UInt8Array = np.asarray(cv2.resize(image, size, interpolation=cv2.INTER_AREA))
    return out


def render_frames(
    renderer: Callable[[int], Sequence[FrameT]],
    seeds: Iterable[int],
    frames: int,
    convert: Callable[[FrameT], ItemT],
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list[ItemT], list[int]]:
    """``frames`` frames from consecutive ``seeds`` (as many as needed) and each one's seed.

    Each frame is converted as it arrives: full-resolution renders of a whole training set
    would not fit in memory, the converted (working-resolution) ones do.
    """
    items: list[ItemT] = []
    origin: list[int] = []
    for seed in seeds:
        if len(items) >= frames:
            break
        for frame in renderer(seed):
            if len(items) >= frames:
                break
            items.append(convert(frame))
            origin.append(seed)
        if progress is not None:
            progress(len(items), frames)
    if len(items) < frames:
        raise ValueError(f"the seeds gave {len(items)} frames, {frames} were asked for")
    return items, origin


def normalisation(images: UInt8Array) -> tuple[Stats, Stats]:
    """Per-channel mean and std (of x/255) over a subsample of ``images``."""
    sample = images[:: max(1, len(images) // 64)].reshape(-1, 3).astype(np.float64) / 255.0
    mean = sample.mean(axis=0)
    std = np.maximum(sample.std(axis=0), 1e-3)
    return (
        (float(mean[0]), float(mean[1]), float(mean[2])),
        (float(std[0]), float(std[1]), float(std[2])),
    )


def to_input(images: UInt8Array) -> torch.Tensor:
    """N×h×w×3 uint8 → N×3×h×w float in [0, 1]."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0


def photometric(batch: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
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


# --------------------------------------------------------------------------------------------
# Inference
# --------------------------------------------------------------------------------------------


def predict(
    model: torch.nn.Module,
    images: UInt8Array,
    mean: Sequence[float],
    std: Sequence[float],
    head: Callable[[torch.Tensor], npt.NDArray[ScalarT]],
    batch_size: int = 8,
) -> npt.NDArray[ScalarT]:
    """``head`` of the network's output for working-resolution ``images``, batch by batch."""
    import torch

    mean_t = torch.tensor(mean).view(1, 3, 1, 1)
    std_t = torch.tensor(std).view(1, 3, 1, 1)
    parts: list[npt.NDArray[ScalarT]] = []
    model.eval()
    with torch.inference_mode():
        for start in range(0, len(images), batch_size):
            x = (to_input(images[start : start + batch_size]) - mean_t) / std_t
            parts.append(head(model(x)))
    return np.concatenate(parts)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopConfig:
    """Hyper-parameters both networks' configs share; each sets its own number of epochs."""

    epochs: int = 14
    batch_size: int = 8
    #: random crop (width, height) of the working image per sample, multiples of 8: about half
    #: the pixels, so twice the steps in the same time, and a translation augmentation; the
    #: networks are fully convolutional and run on whole images afterwards. None = no crop.
    crop: tuple[int, int] | None = (224, 176)
    learning_rate: float = 4e-3
    weight_decay: float = 1e-4
    base_channels: int = 16
    seed: int = 0
    threads: int = 1
    #: stop after this many optimiser steps (smoke tests); None = all epochs
    max_steps: int | None = None
    #: stop starting new epochs after this much wall time, seconds; None = no limit
    max_seconds: float | None = None


@dataclass(frozen=True)
class Validation(Generic[DetailT]):
    """One epoch's validation, as the network's module judges it.

    Attributes:
        record: numbers added to the epoch's history entry (and its log line).
        score: model selection, larger is better.
        detail: what the report keeps of the best epoch.
    """

    record: Mapping[str, float]
    score: float
    detail: DetailT


@dataclass
class TrainedModel:
    """What every training report holds, and all :func:`save_training` needs of one."""

    state_dict: dict[str, Any]
    mean: Stats
    std: Stats
    steps: int
    epochs_run: int
    best_epoch: int
    seconds: float


@dataclass
class FitResult(TrainedModel, Generic[DetailT]):
    """What :func:`fit` did; ``best`` is the best epoch's validation detail (None without)."""

    best: DetailT | None = None
    history: list[dict[str, float]] = field(default_factory=list)


def fit(
    train_images: UInt8Array,
    config: LoopConfig,
    build_model: Callable[[], torch.nn.Module],
    sample: Callable[[IntArray, np.random.Generator], tuple[UInt8Array, BatchT]],
    loss: Callable[[torch.Tensor, BatchT], torch.Tensor],
    validate: Callable[[torch.nn.Module, Stats, Stats], Validation[DetailT]] | None = None,
    log: Callable[[str], None] | None = None,
) -> FitResult[DetailT]:
    """Train the model ``build_model`` makes; keep the epoch ``validate`` scores best.

    Args:
        train_images: the training set's N×h×w×3 images; their order is shuffled per epoch and
            ``sample`` is handed the (sorted) indices of each batch.
        config: epochs, batch size, optimiser, seed, threads and limits.
        build_model: called once, after seeding, so the initial weights follow the seed.
        sample: the batch's images (cropped as the network's module wants) and its targets;
            it draws from the loop's NumPy generator, the one that shuffles, so that one seed
            reproduces the run.
        loss: of the network's output and the targets.
        validate: after each epoch; None keeps the last epoch.
        log: one line per epoch.
    """
    import torch

    if len(train_images) == 0:
        raise ValueError("the training set is empty")
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    order_rng = np.random.default_rng(config.seed)
    mean, std = normalisation(train_images)
    mean_t = torch.tensor(mean).view(1, 3, 1, 1)
    std_t = torch.tensor(std).view(1, 3, 1, 1)
    model = build_model()
    optimiser = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    size = len(train_images)
    steps_per_epoch = math.ceil(size / config.batch_size)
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
    best: DetailT | None = None
    history: list[dict[str, float]] = []
    epochs_run = 0
    for epoch in range(1, config.epochs + 1):
        model.train()
        order = order_rng.permutation(size)
        running = 0.0
        batches = 0
        for start in range(0, len(order), config.batch_size):
            if steps >= total_steps:
                break
            index = np.sort(order[start : start + config.batch_size])
            images, targets = sample(index, order_rng)
            x = (photometric(to_input(images), generator) - mean_t) / std_t
            value = loss(model(x), targets)
            optimiser.zero_grad(set_to_none=True)
            value.backward()  # type: ignore[no-untyped-call]
            optimiser.step()
            schedule.step()
            steps += 1
            running += float(value.detach())
            batches += 1
        epochs_run = epoch
        record: dict[str, float] = {
            "epoch": float(epoch),
            "loss": running / max(batches, 1),
            "seconds": time.perf_counter() - started,
        }
        detail: DetailT | None = None
        if validate is not None:
            validation = validate(model, mean, std)
            record.update(validation.record)
            score, detail = validation.score, validation.detail
        else:
            score = float(epoch)  # ever larger: the last epoch is kept
        history.append(record)
        if log is not None:
            shown = " ".join(f"{k}={v:.3f}" for k, v in record.items() if k != "epoch")
            log(f"epoch {epoch}/{config.epochs} {shown}")
        if score >= best_score:
            best_score, best_epoch, best = score, epoch, detail
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        out_of_time = (
            config.max_seconds is not None
            and time.perf_counter() - started > config.max_seconds
        )
        if steps >= total_steps or out_of_time:
            break
    return FitResult(
        state_dict=best_state,
        mean=mean,
        std=std,
        steps=steps,
        epochs_run=epochs_run,
        best_epoch=best_epoch,
        seconds=time.perf_counter() - started,
        best=best,
        history=history,
    )


def save_training(
    report: TrainedModel,
    path: str | Path,
    config: LoopConfig,
    provenance: Mapping[str, Any],
    description: Mapping[str, Any],
    hyper_parameters: Mapping[str, Any],
    validation: Mapping[str, Any],
) -> tuple[Path, Path]:
    """Write ``path`` (the state_dict) and ``path`` with ``.json`` (metadata); return both.

    Args:
        description: the network's own top-level metadata (architecture, outputs, input size…)
            as its loader reads it, in the order it is to appear.
        hyper_parameters: the network's own training settings, after the shared ones.
        validation: the best epoch's validation results.
    """
    import torch

    weights = Path(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    torch.save(report.state_dict, weights)
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    metadata = {
        "format": 1,
        **description,
        "input_layout": INPUT_LAYOUT,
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
            **hyper_parameters,
            "seed": config.seed,
            "threads": config.threads,
            "seconds": round(report.seconds, 1),
            **validation,
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
    }
    meta_path = weights.with_suffix(".json")
    meta_path.write_text(json.dumps(metadata, indent=2) + "\n")
    return weights, meta_path
