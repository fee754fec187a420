"""A compact U-Net for tissue segmentation of endoscope images (DESIGN §9, issue 4 §2).

Four levels (1, 1/2, 1/4, 1/8 of the working resolution). Every block after the stem is
depthwise-separable (3×3 depthwise + 1×1 pointwise, each followed by batch norm and ReLU):
at the working resolution of 320×256 a plain 3×3 U-Net with 16 base channels (16–128
channels, concatenated skips) costs about 3.3 GMAC per frame, this one 0.3 GMAC (54 k
parameters). Two choices keep the full-resolution level cheap:

* decoder skips are *added* after a 1×1 projection instead of concatenated, so the decoder
  block at each level has as many channels as the encoder block there;
* the bottleneck uses dilated depthwise convolutions (dilation 2 and 4) for context
  (liver vs. background is decided by where a pixel lies, not by its colour alone) without a
  fifth level.

The head predicts one logit per class at the working resolution; callers upsample the logits
(bilinear) to the image size, which gives sub-pixel mask edges.

This module imports torch at import time; ``perception.segmentation`` imports it only when the
builtin backend first runs, so importing perception never pulls torch in.
"""

from __future__ import annotations

import copy
import itertools

from torch import Tensor, nn
from torch.nn import functional
from torch.nn.utils.fusion import fuse_conv_bn_eval

__all__ = ["CompactUNet", "SeparableBlock", "count_parameters", "fuse_batchnorm"]


class SeparableBlock(nn.Sequential):
    """Depthwise 3×3 (optionally strided or dilated) → BN → ReLU → pointwise 1×1 → BN → ReLU."""

    def __init__(
        self, in_channels: int, out_channels: int, stride: int = 1, dilation: int = 1
    ) -> None:
        super().__init__(
            nn.Conv2d(
                in_channels,
                in_channels,
                3,
                stride=stride,
                padding=dilation,
                dilation=dilation,
                groups=in_channels,
                bias=False,
            ),
            nn.BatchNorm2d(in_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(in_channels, out_channels, 1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class CompactUNet(nn.Module):
    """U-Net of separable blocks; input N×3×H×W (normalised), output N×C×H×W logits.

    H and W must be multiples of 8 (three poolings).

    Args:
        num_classes: output channels.
        base_channels: channels at full working resolution; the levels below have
            2×, 4× and 6× as many.
    """

    def __init__(self, num_classes: int, base_channels: int = 16) -> None:
        super().__init__()
        c0, c1, c2, c3 = (base_channels * m for m in (1, 2, 4, 6))
        self.num_classes = num_classes
        self.base_channels = base_channels
        self.stem = nn.Sequential(
            nn.Conv2d(3, c0, 3, padding=1, bias=False),
            nn.BatchNorm2d(c0),
            nn.ReLU(inplace=True),
            SeparableBlock(c0, c0),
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
        self.dec1 = SeparableBlock(c1, c1)
        self.lat0 = nn.Conv2d(c1, c0, 1, bias=False)
        self.dec0 = SeparableBlock(c0, c0)
        self.head = nn.Conv2d(c0, num_classes, 1)

    def forward(self, x: Tensor) -> Tensor:
        e0 = self.stem(x)
        e1 = self.enc1(e0)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(e2 + _up(self.lat2(e3)))
        d1 = self.dec1(e1 + _up(self.lat1(d2)))
        d0 = self.dec0(e0 + _up(self.lat0(d1)))
        out: Tensor = self.head(d0)
        return out


def _up(x: Tensor) -> Tensor:
    return functional.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(int(p.numel()) for p in model.parameters() if p.requires_grad)


def fuse_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of ``model`` for inference: every Conv2d → BatchNorm2d pair folded into one conv.

    Folding removes a third of the layers' passes over memory (≈ 20 % of the time on one CPU
    core at 320×256). The copy is in eval mode; the original is not touched.
    """
    fused = copy.deepcopy(model).eval()
    for module in fused.modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules)
        for first, second in itertools.pairwise(names):
            conv, norm = module._modules[first], module._modules[second]
            if isinstance(conv, nn.Conv2d) and isinstance(norm, nn.BatchNorm2d):
                module._modules[first] = fuse_conv_bn_eval(conv, norm)
                module._modules[second] = nn.Identity()
    return fused
