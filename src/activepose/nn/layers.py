"""Convolution blocks shared by MEC-Net's decoder and the detector's."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["conv_bn_relu", "UpBlock"]


def conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    """3×3 convolution (no bias), batch norm, ReLU; keeps the spatial size."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class UpBlock(nn.Module):
    """Upsample ×2, concatenate the skip connection, two 3×3 convolutions.

    ``forward(x (B, cin, h, w), skip (B, cskip, H, W))`` -> ``(B, cout, H, W)``.
    """

    def __init__(self, cin: int, cskip: int, cout: int):
        super().__init__()
        self.body = nn.Sequential(conv_bn_relu(cin + cskip, cout), conv_bn_relu(cout, cout))

    def forward(self, x, skip):
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.body(torch.cat([x, skip], 1))
