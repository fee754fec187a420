"""A compact heatmap network for instrument keypoints (DESIGN §9, issue 4 §4).

The encoder is :class:`~perception.models.unet.CompactUNet`'s, built from the same
:class:`~perception.models.unet.SeparableBlock`: a plain 3×3 stem at the working resolution
(320×256 for the shipped weights), then levels at 1/2, 1/4 and 1/8 with stride-2 depthwise
downsampling and dilated (2, 4) blocks at the bottleneck. The decoder stops at **1/2 of the
working resolution** (160×128, a quarter of the endoscope's 640×512 in each direction): the
full-resolution decoder level of the segmentation network is its most expensive part and a
keypoint needs no mask edge, only a peak whose position the decoding below recovers to a
fraction of a heatmap pixel.

The head predicts one logit map per keypoint (FBF 5 + PCH 8 = 13 for the shipped weights);
``sigmoid(logit)`` is trained towards a Gaussian of σ = 1 heatmap pixel around the true
position, zero everywhere for a keypoint the camera does not see. Decoding
(:func:`decode_heatmaps`) takes each map's maximum, reports the keypoint only where the peak
clears a confidence threshold (NaN otherwise, never a guess), and refines the peak's position
by a quadratic fit of the log-heatmap over its 3×3 neighbourhood: the log of a Gaussian is a
quadratic, so the fit is exact for a well-trained map (the "DARK" refinement of pose
estimation) and costs nothing next to a soft-argmax window.

Heatmap pixel ``(i, j)`` covers the working-image pixels ``2j, 2j + 1`` (columns); its centre is
working column ``2j + 0.5``, i.e. image column ``(j + 0.5) · W / w − 0.5`` for an image of
width ``W`` and a heatmap of width ``w`` (pixel-centre coordinates, as the keypoint contract).

This module imports torch at import time; ``perception.keypoints_builtin`` imports it only when
the backend first runs, so importing perception never pulls torch in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from torch import Tensor, nn
from torch.nn import functional

from perception.models.unet import SeparableBlock

__all__ = ["HEATMAP_STRIDE", "HeatmapPeaks", "KeypointHeatmapNet", "decode_heatmaps",
           "heatmap_to_image", "image_to_heatmap"]

#: Input pixels per heatmap pixel.
HEATMAP_STRIDE = 2

FloatArray = npt.NDArray[np.float64]


class KeypointHeatmapNet(nn.Module):
    """Separable encoder–decoder; input N×3×H×W (normalised), output N×K×H/2×W/2 logits.

    H and W must be multiples of 8 (three downsamplings).

    Args:
        num_keypoints: output maps.
        base_channels: channels at the working resolution; the levels below have 2×, 4× and
            6× as many (as :class:`~perception.models.unet.CompactUNet`).
    """

    def __init__(self, num_keypoints: int, base_channels: int = 16) -> None:
        super().__init__()
        c0, c1, c2, c3 = (base_channels * m for m in (1, 2, 4, 6))
        self.num_keypoints = num_keypoints
        self.base_channels = base_channels
        self.stem = nn.Sequential(
            nn.Conv2d(3, c0, 3, padding=1, bias=False),
            nn.BatchNorm2d(c0),
            nn.ReLU(inplace=True),
        )
        self.enc1 = nn.Sequential(SeparableBlock(c0, c1, stride=2), SeparableBlock(c1, c1))
        self.enc2 = nn.Sequential(SeparableBlock(c1, c2, stride=2), SeparableBlock(c2, c2))
        self.enc3 = nn.Sequential(
            SeparableBlock(c2, c3, stride=2),
            SeparableBlock(c3, c3, dilation=2),
            SeparableBlock(c3, c3, dilation=4),
        )
        self.lat2 = nn.Conv2d(c3, c2, 1, bias=False)
        self.dec2 = SeparableBlock(c2, c2)
        self.lat1 = nn.Conv2d(c2, c1, 1, bias=False)
        self.dec1 = nn.Sequential(SeparableBlock(c1, c1), SeparableBlock(c1, c1))
        self.head = nn.Conv2d(c1, num_keypoints, 1)
        # Start every map near "nothing here" (sigmoid ≈ 0.01): the targets are almost all
        # zero, and a 0.5 start spends the first epoch unlearning it.
        assert self.head.bias is not None
        nn.init.constant_(self.head.bias, -4.6)

    def forward(self, x: Tensor) -> Tensor:
        e1 = self.enc1(self.stem(x))
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(e2 + _up(self.lat2(e3)))
        d1 = self.dec1(e1 + _up(self.lat1(d2)))
        out: Tensor = self.head(d1)
        return out


def _up(x: Tensor) -> Tensor:
    return functional.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


def image_to_heatmap(uv: FloatArray, image_size: tuple[int, int],
                     heatmap_size: tuple[int, int]) -> FloatArray:
    """Image pixel-centre coordinates (u, v) → heatmap pixel-centre coordinates."""
    scale = np.array([heatmap_size[0] / image_size[0], heatmap_size[1] / image_size[1]])
    out: FloatArray = (np.asarray(uv, dtype=np.float64) + 0.5) * scale - 0.5
    return out


def heatmap_to_image(xy: FloatArray, image_size: tuple[int, int],
                     heatmap_size: tuple[int, int]) -> FloatArray:
    """Heatmap pixel-centre coordinates → image pixel-centre coordinates (u, v)."""
    scale = np.array([image_size[0] / heatmap_size[0], image_size[1] / heatmap_size[1]])
    out: FloatArray = (np.asarray(xy, dtype=np.float64) + 0.5) * scale - 0.5
    return out


@dataclass(frozen=True)
class HeatmapPeaks:
    """Decoded maps: K positions in heatmap pixels (NaN below threshold) and K peak values."""

    xy: FloatArray
    peak: FloatArray


def decode_heatmaps(heatmaps: npt.ArrayLike, threshold: float) -> HeatmapPeaks:
    """Peak per map of K×h×w probabilities, refined to a fraction of a pixel.

    A map whose maximum is below ``threshold`` gives NaN. The refinement is one Newton step of
    the log-probability from the maximum pixel, from its 3×3 neighbourhood (central
    differences, with the mixed derivative), clipped to ±0.5 px: beyond that the maximum
    pixel would have been another. At the border the missing side is mirrored, so the step
    along that axis is 0.
    """
    maps = np.asarray(heatmaps, dtype=np.float64)
    if maps.ndim != 3:
        raise ValueError(f"heatmaps must be K×h×w, got {maps.shape}")
    k, height, width = maps.shape
    flat = maps.reshape(k, -1)
    index = flat.argmax(axis=1)
    peak = flat[np.arange(k), index]
    rows, cols = np.divmod(index, width)
    xy = np.full((k, 2), np.nan)
    log = np.log(np.clip(maps, 1e-6, 1.0))
    for i in range(k):
        if not peak[i] >= threshold:  # also catches NaN
            continue
        r, c = int(rows[i]), int(cols[i])

        def at(dr: int, dc: int, i: int = i, r: int = r, c: int = c) -> float:
            rr = min(max(r + dr, 0), height - 1)
            cc = min(max(c + dc, 0), width - 1)
            if rr != r + dr:
                rr = min(max(r - dr, 0), height - 1)
            if cc != c + dc:
                cc = min(max(c - dc, 0), width - 1)
            return float(log[i, rr, cc])

        centre = at(0, 0)
        gx = 0.5 * (at(0, 1) - at(0, -1))
        gy = 0.5 * (at(1, 0) - at(-1, 0))
        hxx = at(0, 1) - 2.0 * centre + at(0, -1)
        hyy = at(1, 0) - 2.0 * centre + at(-1, 0)
        hxy = 0.25 * (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1))
        det = hxx * hyy - hxy * hxy
        dx = dy = 0.0
        if hxx < 0 and det > 1e-9:  # a maximum: negative-definite Hessian
            dx = -(hyy * gx - hxy * gy) / det
            dy = -(hxx * gy - hxy * gx) / det
        xy[i] = (c + float(np.clip(dx, -0.5, 0.5)), r + float(np.clip(dy, -0.5, 0.5)))
    return HeatmapPeaks(xy, peak)
