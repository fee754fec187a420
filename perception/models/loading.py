"""Loading a shipped network for inference: the steps every builtin backend shares.

Weights are a ``state_dict`` file beside a ``.json`` of metadata; a missing file or weights
that do not fit the metadata are set-up errors (raised), never a silently untrained network.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from perception.models.unet import fuse_batchnorm


def metadata_path(weights: Path, kind: str) -> Path:
    """The metadata beside ``weights``; raises if either file is missing."""
    meta = weights.with_suffix(".json")
    if not weights.is_file():
        raise FileNotFoundError(f"{kind} weights not found: {weights}")
    if not meta.is_file():
        raise FileNotFoundError(f"{kind} metadata not found: {meta}")
    return meta


def pick_device(requested: str | None, threads: int | None) -> torch.device:
    """``requested``, or CUDA when available, else the CPU; sets torch's threads if given."""
    if threads is not None:
        torch.set_num_threads(threads)
    if requested is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(requested)


def load_for_inference(model: nn.Module, weights: Path, device: torch.device) -> nn.Module:
    """Load ``weights`` into ``model``, fold batch norm, move it to ``device``, channels-last."""
    state = torch.load(weights, map_location="cpu", weights_only=True)
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(f"{weights}: weights do not fit the metadata ({exc})") from exc
    fused = fuse_batchnorm(model).to(device)
    # channels-last is ≈ 20 % faster on one CPU core; Module.to's typed overloads omit the
    # memory_format keyword that it accepts.
    fused.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    return fused


def normaliser(
    mean: tuple[float, float, float] | list[float],
    std: tuple[float, float, float] | list[float],
    device: torch.device,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and std as 1×3×1×1 tensors on ``device``."""
    return (
        torch.tensor(mean, device=device).view(1, 3, 1, 1),
        torch.tensor(std, device=device).view(1, 3, 1, 1),
    )
