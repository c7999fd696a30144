"""ResNet encoder written in the project (standard BasicBlocks), width and depth configurable.

torchvision does not run beside the CPU build of torch used here, so the encoder is our own. With
``width=64, layers=(2, 2, 2, 2)`` it is exactly ResNet-18's feature extractor (the paper's backbone);
``width=32`` is the half-width default for CPU; ``layers=(1, 1, 1, 1)`` is a ResNet-10.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from activepose.errors import InputError

__all__ = ["ResNetConfig", "BasicBlock", "ResNetEncoder"]


@dataclass(frozen=True)
class ResNetConfig:
    """Architecture of a :class:`ResNetEncoder`."""

    width: int = 32
    """Channels of the first stage; stages have width × (1, 2, 4, 8). 64 is ResNet-18, 32 half width."""
    layers: tuple[int, ...] = (2, 2, 2, 2)
    """BasicBlocks per stage: (2, 2, 2, 2) is ResNet-18, (1, 1, 1, 1) ResNet-10."""

    def __post_init__(self):
        if self.width < 4 or len(self.layers) != 4 or min(self.layers) < 1:
            raise InputError(f"need width >= 4 and four stages of >= 1 block, got {self}")

    @property
    def channels(self) -> tuple[int, ...]:
        """Channels of the features returned by the encoder: stem (stride 2), stages (strides 4..32)."""
        return (self.width,) + tuple(self.width * m for m in (1, 2, 4, 8))


class BasicBlock(nn.Module):
    """Two 3×3 convolutions with a residual connection (He et al. 2016)."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.down is None else self.down(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + idt)


class ResNetEncoder(nn.Module):
    """ResNet feature pyramid: ``forward(x (B, 3, H, W))`` -> list of 5 maps at strides 2, 4, 8, 16, 32.

    H and W must be multiples of 32.
    """

    def __init__(self, cfg: ResNetConfig = ResNetConfig()):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.stem = nn.Sequential(nn.Conv2d(3, w, 7, 2, 3, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True))
        self.pool = nn.MaxPool2d(3, 2, 1)
        stages, cin = [], w
        for i, n in enumerate(cfg.layers):
            cout = w * 2**i
            blocks = [BasicBlock(cin, cout, 1 if i == 0 else 2)] + [BasicBlock(cout, cout) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = cout
        self.stages = nn.ModuleList(stages)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)  # each block starts as the identity: stabler early training

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if x.ndim != 4 or x.shape[1] != 3 or x.shape[2] % 32 or x.shape[3] % 32:
            raise InputError(f"expected (B, 3, H, W) with H, W multiples of 32, got {tuple(x.shape)}")
        feats = [self.stem(x)]
        y = self.pool(feats[0])
        for s in self.stages:
            y = s(y)
            feats.append(y)
        return feats
