"""MEC-Net: ResNet encoder + U-Net decoder with mask, edge-map and centre vector-field heads.

Paper §3.2 (after PoseCNN/PVNet): per 128² crop of a detection, a visible-mask logit, an edge-map
logit and a unit 2D vector per pixel pointing at the projected object origin; the centre and its
covariance come from RANSAC voting (:mod:`activepose.net.voting`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from activepose.errors import InputError

from ..nn.layers import UpBlock, conv_bn_relu
from ..nn.resnet import ResNetConfig, ResNetEncoder

__all__ = ["MECNetConfig", "MECNet", "MECNetOutput", "mecnet_loss", "masked_field_loss", "narrow_decoder_state"]


@dataclass(frozen=True)
class MECNetConfig:
    """Architecture of a :class:`MECNet`."""

    encoder: ResNetConfig = field(default_factory=ResNetConfig)
    """Backbone; the default is the half-width ResNet-18 (CPU). ``ResNetConfig(width=64)`` is the paper's."""
    decoder_width: int = 32
    """Channels of the finest decoder level; coarser levels use 2× and 4× (capped by the skip width)."""
    crop: int = 128
    """Input crop side, pixels (a multiple of 32)."""
    full_res: bool = False
    """Decode down to stride 1 (with a skip from the pixels); False: heads at stride 2, logits upsampled
    bilinearly. Crops of ~50 px boxes are upsampled ×2.5, so stride 2 is still finer than an image pixel,
    at about half the training cost."""

    def __post_init__(self):
        if self.crop % 32 or self.crop < 32:
            raise InputError(f"crop must be a positive multiple of 32, got {self.crop}")


@dataclass
class MECNetOutput:
    """Raw network output for a batch of B crops of side S."""

    mask: torch.Tensor
    """(B, S, S) visible-mask logits."""
    edge: torch.Tensor
    """(B, S, S) edge-map logits."""
    field: torch.Tensor
    """(B, 2, S, S) vector field (x, y) to the centre, not normalised."""


class MECNet(nn.Module):
    """``forward(x (B, 3, S, S) float, normalised)`` -> :class:`MECNetOutput` at full crop resolution."""

    def __init__(self, cfg: MECNetConfig = MECNetConfig()):
        super().__init__()
        self.cfg = cfg
        self.encoder = ResNetEncoder(cfg.encoder)
        c = cfg.encoder.channels  # strides 2, 4, 8, 16, 32
        d = cfg.decoder_width
        self.up16 = UpBlock(c[4], c[3], 4 * d)
        self.up8 = UpBlock(4 * d, c[2], 2 * d)
        self.up4 = UpBlock(2 * d, c[1], 2 * d)
        self.up2 = UpBlock(2 * d, c[0], d)
        # Optional full resolution: a light skip straight from the pixels for 1 px edge precision.
        if cfg.full_res:
            self.full = nn.Sequential(conv_bn_relu(3, d // 2))
            self.up1 = UpBlock(d, d // 2, d)
        self.head = nn.Conv2d(d, 4, 1)  # mask, edge, field x, field y

    def forward(self, x: torch.Tensor) -> MECNetOutput:
        o = self.head_maps(x)
        return MECNetOutput(mask=o[:, 0], edge=o[:, 1], field=o[:, 2:4])

    def head_maps(self, x: torch.Tensor) -> torch.Tensor:
        """The 1×1 head's channels ``(B, C, S, S)`` float32 at full crop resolution, of crops ``x (B, 3, S, S)``
        (the encoder, the decoder and ``self.head``: a network with another head, e.g. the PVNet baseline's,
        reuses the rest)."""
        s = self.cfg.crop
        if x.ndim != 4 or tuple(x.shape[1:]) != (3, s, s):
            raise InputError(f"expected (B, 3, {s}, {s}) crops, got {tuple(x.shape)}")
        f = self.encoder(x)
        y = self.up16(f[4], f[3])
        y = self.up8(y, f[2])
        y = self.up4(y, f[1])
        y = self.up2(y, f[0])
        if self.cfg.full_res:
            y = self.up1(y, self.full(x))
        o = self.head(y).float()
        if not self.cfg.full_res:
            o = F.interpolate(o, size=(s, s), mode="bilinear", align_corners=False)
        return o


_DECODER = (("up16", 4), ("up8", 2), ("up4", 2), ("up2", 1))
"""The decoder's blocks, fine to coarse reversed, and their output width in units of ``decoder_width``."""


def narrow_decoder_state(state: dict, cfg: MECNetConfig, width: int) -> dict:
    """The state of a MEC-Net of ``cfg`` with ``decoder_width=width`` (at most ``cfg``'s) made from ``state``,
    a state of ``cfg``'s network: each decoder convolution keeps the output channels whose batch norm has
    the largest |γ| (network slimming, Liu et al. 2017), the convolution after it the matching input channels;
    the encoder is kept whole. A start for fine-tuning: the narrower network's outputs are not the wider's.
    """
    if cfg.full_res:
        raise InputError("narrowing a full-resolution decoder (full_res=True) is not supported")
    if not 1 <= width <= cfg.decoder_width:
        raise InputError(f"decoder width {width}: expected 1 to the network's {cfg.decoder_width}")
    out = dict(state)
    kept = None  # channels kept of the previous block's output (None: the encoder's, all of them)
    n_up = 0  # the previous block's output channels, in the wide network
    for name, mult in _DECODER:
        for j in (0, 1):
            conv, bn = f"{name}.body.{j}.0.weight", f"{name}.body.{j}.1."
            w = state[conv]
            if kept is None:
                cols = torch.arange(w.shape[1])
            elif j == 0:  # input: the upsampled previous output, then the encoder's skip (whole)
                cols = torch.cat([kept, torch.arange(n_up, w.shape[1])])
            else:
                cols = kept
            kept = torch.sort(state[bn + "weight"].abs().topk(mult * width).indices).values
            out[conv] = w[kept][:, cols].clone()
            for k in ("weight", "bias", "running_mean", "running_var"):
                out[bn + k] = state[bn + k][kept].clone()
        n_up = mult * cfg.decoder_width
    out["head.weight"] = state["head.weight"][:, kept].clone()
    return out


def mecnet_loss(out: MECNetOutput, mask: torch.Tensor, edge: torch.Tensor, field: torch.Tensor,
                weights: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> tuple[torch.Tensor, dict]:
    """Loss of a batch: mask BCE, class-balanced edge BCE, smooth-L1 of the unit field on mask pixels.

    ``mask``, ``edge``: (B, S, S) float {0, 1} targets; ``field``: (B, 2, S, S) unit vectors (any value
    off the mask). Returns the total and its parts (floats) for logging.
    """
    l_mask = F.binary_cross_entropy_with_logits(out.mask, mask)
    # Edge pixels are ~3 % of a crop: weight each class by the other's share (HED-style balance).
    pos = edge.mean(dim=(1, 2), keepdim=True).clamp(1e-3, 1 - 1e-3)
    w = torch.where(edge > 0.5, 1 - pos, pos) * 2.0
    l_edge = F.binary_cross_entropy_with_logits(out.edge, edge, weight=w)
    l_field = masked_field_loss(out.field, field, mask)
    total = weights[0] * l_mask + weights[1] * l_edge + weights[2] * l_field
    return total, {"mask": l_mask.item(), "edge": l_edge.item(), "field": l_field.item()}


def masked_field_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 between vector fields ``pred`` and ``target (B, C, S, S)`` on the pixels of ``mask (B, S, S)``,
    averaged over those pixels and the ``C`` channels (PVNet's vote loss; C = 2 for MEC-Net's one field)."""
    m = mask.unsqueeze(1)
    C = pred.shape[1]
    return (F.smooth_l1_loss(pred, target, reduction="none") * m).sum() / (C * m.sum()).clamp(min=1.0)
