"""Detector training frames from BOP scenes: network-size images and visible boxes."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import numpy as np
import torch

from activepose.errors import InputError

from ..data.bop import list_scenes, load_scene
from .centernet import CenterNetConfig, prepare_frames

__all__ = ["FrameSet", "build_frame_set", "frame_sampler"]

log = logging.getLogger(__name__)


@dataclass
class FrameSet:
    """N frames at network input size (h, w) with their boxes in network-input pixels."""

    images: torch.Tensor
    """(N, 3, h, w) uint8, scaled and padded (see :func:`~activepose.detect.centernet.prepare_frames`)."""
    boxes: list[np.ndarray]
    """Per frame (M, 4) xyxy boxes of the instances visible enough to be detected."""


def build_frame_set(dataset: str | os.PathLike, cfg: CenterNetConfig, scenes: list[int] | None = None,
                    min_visib: float = 0.3, progress: bool = True) -> FrameSet:
    """Frames of the given scenes (indices into the dataset's scene list), boxes from ``bbox_visib``."""
    paths = list_scenes(dataset)
    paths = paths if scenes is None else [paths[i] for i in scenes]
    imgs, boxes = [], []
    from rich.progress import Progress

    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task("detector frames", total=len(paths))
        for p in paths:
            sc = load_scene(p)
            for i in range(len(sc.im_ids)):
                im = sc.rgb(i)
                if (im.shape[1], im.shape[0]) != tuple(cfg.image_size):
                    raise InputError(f"{p}: images are {im.shape[1]}×{im.shape[0]}, the detector expects "
                                     f"{cfg.image_size[0]}×{cfg.image_size[1]}")
                imgs.append(prepare_frames(im[None], cfg)[0])
                b = [g["bbox_visib"] for g in sc.gt[i] if g["visib_fract"] >= min_visib and g["bbox_visib"]
                     and g["bbox_visib"][2] > 1]
                b = np.array(b, float).reshape(-1, 4)
                boxes.append(np.column_stack([b[:, :2], b[:, :2] + b[:, 2:]]) * cfg.input_scale)
            bar.advance(task)
    log.info("%d detector frames from %d scenes", len(imgs), len(paths))
    return FrameSet(torch.stack(imgs), boxes)


def check_crop(crop: int | None) -> None:
    """Raise if ``crop`` (a training window's side, network-input px) is not a positive multiple of 32."""
    if crop is not None and (crop < 32 or crop % 32):
        raise InputError(f"detector crop must be a positive multiple of 32 (the encoder's stride), got {crop}")


def frame_sampler(fs: FrameSet, batch: int, cfg: CenterNetConfig, color: float = 0.2, crop: int | None = None,
                  on_part: float = 0.5):
    """Batches (normalised inputs, CenterNet targets) with horizontal flips and colour jitter.

    ``crop``: train on random ``crop × crop`` windows (network-input pixels, a multiple of 32) of the
    frames instead of whole frames. The detector is fully convolutional, so a window teaches it what
    the whole frame does around each part, at a fraction of the cost of a step; a window holds the
    parts whose box centre falls inside it (their boxes unclipped: the size target is the part's).
    ``on_part``: the share of windows placed at random around a random part's box centre instead of anywhere in
    the frame; a small bin seen from afar (a dense pile in a 14 cm tray fills a tenth of the frame) would
    otherwise give mostly empty windows.
    """
    from .centernet import STRIDE, centernet_targets

    W, H = cfg.input_size
    w_valid = round(cfg.image_size[0] * cfg.input_scale)
    h_valid = round(cfg.image_size[1] * cfg.input_scale)
    check_crop(crop)
    if crop is not None:
        cw, ch = min(crop, W), min(crop, H)
        # Offsets on the heatmap's cell grid, within the unpadded image where it is larger than the window.
        nx = max(w_valid - cw, 0) // STRIDE + 1
        ny = max(h_valid - ch, 0) // STRIDE + 1

    def sample(gen: torch.Generator):
        idx = torch.randint(len(fs.boxes), (batch,), generator=gen).tolist()
        bxs = [fs.boxes[i].copy() for i in idx]
        wf = w_valid  # width mirrored by a flip
        if crop is None:
            x = fs.images[idx]
        else:  # windows cut from the stored uint8 frames: no copy or conversion of whole frames
            ox = (torch.randint(nx, (batch,), generator=gen) * STRIDE).tolist()
            oy = (torch.randint(ny, (batch,), generator=gen) * STRIDE).tolist()
            near = (torch.rand(batch, generator=gen) < on_part).tolist()
            pick = torch.rand(batch, 3, generator=gen).tolist()
            for k in range(batch):
                if near[k] and len(bxs[k]):
                    b = bxs[k][min(int(pick[k][0] * len(bxs[k])), len(bxs[k]) - 1)]
                    c = 0.5 * (b[:2] + b[2:])  # window offsets that keep this centre inside, on the cell grid
                    lo = np.maximum(np.floor((c - [cw, ch]) / STRIDE) + 1, 0)  # o > c - side
                    hi = np.minimum(np.floor(c / STRIDE), [nx - 1, ny - 1])
                    if np.all(hi >= lo):
                        ox[k], oy[k] = (int(lo[j] + np.floor(pick[k][1 + j] * (hi[j] - lo[j] + 1))) * STRIDE
                                        for j in (0, 1))
            wins = []
            for k, (i, x0, y0) in enumerate(zip(idx, ox, oy, strict=True)):
                wins.append(fs.images[i, :, y0:y0 + ch, x0:x0 + cw])
                b = bxs[k] - np.array([x0, y0, x0, y0], float)
                c = 0.5 * (b[:, :2] + b[:, 2:])
                bxs[k] = b[(c[:, 0] >= 0) & (c[:, 0] < cw) & (c[:, 1] >= 0) & (c[:, 1] < ch)]
            x = torch.stack(wins)
            wf = cw
        x = x.float() / 255.0
        flip = (torch.rand(batch, generator=gen) < 0.5).tolist()
        for k, f in enumerate(flip):
            if f:  # mirror the valid (unpadded) width only, so the padding stays on the same side
                x[k, :, :, :wf] = x[k, :, :, :wf].flip(-1)
                bxs[k][:, [0, 2]] = wf - bxs[k][:, [2, 0]]
        gain = 1 + color * (2 * torch.rand(batch, 3, 1, 1, generator=gen) - 1)
        x = (x * gain).clamp(0, 1)
        return (x - 0.5) / 0.25, centernet_targets(bxs, cfg, (x.shape[-1], x.shape[-2]))

    return sample
