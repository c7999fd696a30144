"""Anchor-free centre-heatmap detector ("objects as points", Zhou et al. 2019) on the project's ResNet.

The image is scaled by ``input_scale`` (640×480 -> 320×240) and zero-padded to a multiple of 32. The
network predicts, at stride 4 of its input, a centre heatmap, the box size (log pixels of the input)
and the sub-cell offset of the centre. Peaks are found with a 3×3 max-pool (no box NMS needed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from activepose.errors import InputError

from ..nn.layers import UpBlock, conv_bn_relu
from ..nn.resnet import ResNetConfig, ResNetEncoder
from .protocol import check_image

__all__ = ["CenterNetConfig", "CenterNet", "CenterNetDetector", "centernet_targets", "centernet_loss",
           "decode_centernet", "flip_average", "prepare_frames"]

STRIDE = 4


@dataclass(frozen=True)
class CenterNetConfig:
    """Architecture and input geometry of the centre-heatmap detector."""

    encoder: ResNetConfig = field(default_factory=lambda: ResNetConfig(width=32, layers=(1, 1, 1, 1)))
    """Backbone: half-width ResNet-10 by default (≈ 11 ms per 640×480 frame on 2 cores)."""
    head_width: int = 64
    """Channels of the decoder and heads."""
    image_size: tuple[int, int] = (640, 480)
    """(W, H) of the camera images it is trained for; other sizes are refused."""
    input_scale: float = 0.5
    """Image scale fed to the network."""

    @property
    def input_size(self) -> tuple[int, int]:
        """(W, H) of the network input after scaling and padding to multiples of 32."""
        w, h = (round(s * self.input_scale) for s in self.image_size)
        return int(math.ceil(w / 32) * 32), int(math.ceil(h / 32) * 32)


class CenterNet(nn.Module):
    """``forward(x (B, 3, h, w))`` -> (heatmap logits (B, 1, h/4, w/4), log size (B, 2, ..), offset (B, 2, ..))."""

    def __init__(self, cfg: CenterNetConfig = CenterNetConfig()):
        super().__init__()
        self.cfg = cfg
        self.encoder = ResNetEncoder(cfg.encoder)
        c, d = cfg.encoder.channels, cfg.head_width
        self.up16 = UpBlock(c[4], c[3], d)
        self.up8 = UpBlock(d, c[2], d)
        self.up4 = UpBlock(d, c[1], d)
        self.heads = nn.ModuleList([nn.Sequential(conv_bn_relu(d, d), nn.Conv2d(d, k, 1)) for k in (1, 2, 2)])
        nn.init.constant_(self.heads[0][1].bias, -2.19)  # prior 0.1: focal loss starts stable

    def forward(self, x: torch.Tensor):
        f = self.encoder(x)
        y = self.up4(self.up8(self.up16(f[4], f[3]), f[2]), f[1])
        hm, wh, off = (h(y).float() for h in self.heads)
        return hm, wh, off


def prepare_frames(images: np.ndarray, cfg: CenterNetConfig) -> torch.Tensor:
    """uint8 ``(B, H, W, 3)`` camera images -> uint8 ``(B, 3, h, w)`` network-size frames (scaled, padded)."""
    t = torch.from_numpy(np.array(images, copy=True)).permute(0, 3, 1, 2).float()
    w, h = (round(s * cfg.input_scale) for s in cfg.image_size)
    t = F.interpolate(t, size=(h, w), mode="bilinear", antialias=True, align_corners=False)
    W, H = cfg.input_size
    t = F.pad(t, (0, W - w, 0, H - h))
    return t.round().clamp(0, 255).to(torch.uint8)


def centernet_targets(boxes: list[np.ndarray], cfg: CenterNetConfig, size: tuple[int, int] | None = None):
    """Targets for boxes ``(N_b, 4)`` xyxy in *network input* pixels, per image of a batch.

    ``size``: (W, H) of the inputs when they are crops (default ``cfg.input_size``).
    Returns heatmap (B, 1, h, w), size (B, 2, h, w) log px, offset (B, 2, h, w), and a (B, 1, h, w)
    mask of the centre cells where size and offset are supervised.
    """
    W, H = cfg.input_size if size is None else size
    w, h = W // STRIDE, H // STRIDE
    B = len(boxes)
    hm = np.zeros((B, 1, h, w), np.float32)
    wh = np.zeros((B, 2, h, w), np.float32)
    off = np.zeros((B, 2, h, w), np.float32)
    reg = np.zeros((B, 1, h, w), np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    for b, bx in enumerate(boxes):
        for x0, y0, x1, y1 in np.asarray(bx, float).reshape(-1, 4):
            bw, bh = x1 - x0, y1 - y0
            if bw < 1 or bh < 1:
                continue
            c = np.array([(x0 + x1) / 2, (y0 + y1) / 2]) / STRIDE - 0.5  # cell centres at integers
            ci = np.clip(np.round(c).astype(int), 0, [w - 1, h - 1])
            sigma = max(min(bw, bh) / STRIDE / 6.0, 0.7)
            g = np.exp(-((xx - ci[0]) ** 2 + (yy - ci[1]) ** 2) / (2 * sigma**2))
            hm[b, 0] = np.maximum(hm[b, 0], g)
            wh[b, :, ci[1], ci[0]] = np.log([bw, bh])
            off[b, :, ci[1], ci[0]] = c - ci
            reg[b, 0, ci[1], ci[0]] = 1.0
    return tuple(torch.from_numpy(a) for a in (hm, wh, off, reg))


def centernet_loss(out, targets) -> tuple[torch.Tensor, dict]:
    """CenterNet's penalty-reduced focal loss on the heatmap + L1 on size and offset at the centres."""
    hm_logit, wh, off = out
    hm_t, wh_t, off_t, reg = targets
    p = torch.sigmoid(hm_logit).clamp(1e-4, 1 - 1e-4)
    pos = (hm_t > 0.999).float()
    lp = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
    ln = -(torch.log(1 - p) * p**2 * (1 - hm_t) ** 4 * (1 - pos)).sum()
    n = pos.sum().clamp(min=1)
    l_hm = (lp + ln) / n
    l_wh = (F.l1_loss(wh, wh_t, reduction="none") * reg).sum() / (2 * n)
    l_off = (F.l1_loss(off, off_t, reduction="none") * reg).sum() / (2 * n)
    total = l_hm + 2.0 * l_wh + l_off
    return total, {"heatmap": l_hm.item(), "size": l_wh.item(), "offset": l_off.item()}


def decode_centernet(out, threshold: float = 0.3, top_k: int = 100) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per image: boxes (N, 4) xyxy in network-input pixels and scores (N,), sorted by score."""
    hm_logit, wh, off = out
    p = torch.sigmoid(hm_logit)
    peak = p * (F.max_pool2d(p, 3, 1, 1) == p).float()
    B, _, h, w = p.shape
    res = []
    for b in range(B):
        s, idx = peak[b, 0].flatten().topk(min(top_k, h * w))
        keep = s >= threshold
        s, idx = s[keep], idx[keep]
        ys, xs = (idx // w).float(), (idx % w).float()
        cx = (xs + off[b, 0].flatten()[idx] + 0.5) * STRIDE
        cy = (ys + off[b, 1].flatten()[idx] + 0.5) * STRIDE
        bw, bh = wh[b, 0].flatten()[idx].exp(), wh[b, 1].flatten()[idx].exp()
        boxes = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)
        res.append((boxes.cpu().numpy().astype(np.float64), s.cpu().numpy().astype(np.float64)))
    return res


def flip_average(out, out_flipped):
    """Average the outputs of a frame and of its mirror image (test-time flip augmentation).

    ``out_flipped`` is the network's output on ``x.flip(-1)`` of the whole padded input: mirroring the
    padded width (a multiple of 32) keeps the heatmap cells aligned (cell ``i`` <-> ``w - 1 - i``) whatever
    the input scale. The heatmap is averaged as a probability, the log size as is, and the x offset of a
    mirrored cell changes sign (offsets are measured from the cell centre).
    """
    hm, wh, off = out
    hm_f, wh_f, off_f = (t.flip(-1) for t in out_flipped)
    p = 0.5 * (torch.sigmoid(hm) + torch.sigmoid(hm_f))
    off_f = torch.cat([-off_f[:, :1], off_f[:, 1:]], 1)
    return torch.logit(p.clamp(1e-6, 1 - 1e-6)), 0.5 * (wh + wh_f), 0.5 * (off + off_f)


class CenterNetDetector:
    """:class:`~activepose.detect.Detector` over a trained :class:`CenterNet` (eval mode, fp32), run on the device
    its weights are on (move the network first: ``net.to("cuda")``); boxes and scores come back as numpy.

    ``flip``: also run the network on each frame's mirror image and average the two outputs
    (:func:`flip_average`; twice the detector time).
    """

    def __init__(self, net: CenterNet, threshold: float = 0.3, flip: bool = False):
        self.net = net.eval()
        self.cfg = net.cfg
        self.threshold = threshold
        self.flip = bool(flip)
        self._rt = None  # the network compiled by another runtime (use_runtime), or None: the torch module

    def use_runtime(self, runtime: str) -> None:
        """Run the network with ``runtime`` (:func:`~activepose.nn.runtime.compile_network`; ``"torch"``: itself)."""
        from activepose.nn.runtime import compile_network

        W, H = self.cfg.image_size
        example = prepare_frames(np.zeros((1, H, W, 3), np.uint8), self.cfg).float()
        self._rt = None if runtime == "torch" else compile_network(self.net, example, runtime, "centernet")

    def _forward(self, x):
        if self._rt is not None:
            return self._rt(x)
        return self.net(x.contiguous(memory_format=torch.channels_last))

    def detect_batch(self, images: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """``images (B, H, W, 3) uint8`` -> per image (boxes (N, 4) xyxy image px, scores (N,))."""
        images = np.asarray(images)
        if images.ndim != 4:
            raise InputError(f"expected (B, H, W, 3) images, got shape {images.shape}")
        for im in images[:1]:
            check_image(im, self.cfg.image_size)
        dev = next(self.net.parameters()).device
        x = prepare_frames(images, self.cfg).to(dev).float() / 255.0  # uint8 over the bus: a quarter of the bytes
        x = (x - 0.5) / 0.25
        with torch.no_grad():
            out = self._forward(x)
            if self.flip:
                out = flip_average(out, self._forward(x.flip(-1).contiguous()))
        W, H = self.cfg.image_size
        res = []
        for boxes, scores in decode_centernet(out, self.threshold):
            boxes = boxes / self.cfg.input_scale
            boxes[:, 0::2] = boxes[:, 0::2].clip(0, W - 1)
            boxes[:, 1::2] = boxes[:, 1::2].clip(0, H - 1)
            res.append((boxes, scores))
        return res

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W, 3) uint8`` of any size -> (boxes (N, 4) xyxy image px, scores (N,)). An image of another
        size than the network's is fitted into it first (scaled with its aspect kept, then padded), as a camera
        of another resolution sees the same parts larger or smaller."""
        a = check_image(image)
        W, H = self.cfg.image_size
        if (a.shape[1], a.shape[0]) == (W, H):
            return self.detect_batch(a[None])[0]
        s = min(W / a.shape[1], H / a.shape[0])
        w, h = max(1, round(a.shape[1] * s)), max(1, round(a.shape[0] * s))
        t = F.interpolate(torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None].float(), size=(h, w),
                          mode="bilinear", antialias=True, align_corners=False)
        fitted = np.zeros((H, W, 3), np.uint8)
        fitted[:h, :w] = t[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()
        boxes, scores = self.detect_batch(fitted[None])[0]
        boxes = boxes / s
        boxes[:, 0::2] = boxes[:, 0::2].clip(0, a.shape[1] - 1)
        boxes[:, 1::2] = boxes[:, 1::2].clip(0, a.shape[0] - 1)
        return boxes, scores
