"""Detector training frames from BOP scenes: network-size images and visible boxes."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import numpy as np
import torch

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
                    raise ValueError(f"{p}: images are {im.shape[1]}×{im.shape[0]}, the detector expects "
                                     f"{cfg.image_size[0]}×{cfg.image_size[1]}")
                imgs.append(prepare_frames(im[None], cfg)[0])
                b = [g["bbox_visib"] for g in sc.gt[i] if g["visib_fract"] >= min_visib and g["bbox_visib"]
                     and g["bbox_visib"][2] > 1]
                b = np.array(b, float).reshape(-1, 4)
                boxes.append(np.column_stack([b[:, :2], b[:, :2] + b[:, 2:]]) * cfg.input_scale)
            bar.advance(task)
    log.info("%d detector frames from %d scenes", len(imgs), len(paths))
    return FrameSet(torch.stack(imgs), boxes)


def frame_sampler(fs: FrameSet, batch: int, cfg: CenterNetConfig, color: float = 0.2):
    """Batches (normalised inputs, CenterNet targets) with horizontal flips and colour jitter."""
    from .centernet import centernet_targets

    w_valid = round(cfg.image_size[0] * cfg.input_scale)

    def sample(gen: torch.Generator):
        idx = torch.randint(len(fs.boxes), (batch,), generator=gen).tolist()
        x = fs.images[idx].float() / 255.0
        flip = (torch.rand(batch, generator=gen) < 0.5).tolist()
        bxs = []
        for k, (i, f) in enumerate(zip(idx, flip, strict=True)):
            b = fs.boxes[i].copy()
            if f:  # mirror the valid (unpadded) width only, so the padding stays on the same side
                x[k, :, :, :w_valid] = x[k, :, :, :w_valid].flip(-1)
                b[:, [0, 2]] = w_valid - b[:, [2, 0]]
            bxs.append(b)
        gain = 1 + color * (2 * torch.rand(batch, 3, 1, 1, generator=gen) - 1)
        x = (x * gain).clamp(0, 1)
        return (x - 0.5) / 0.25, centernet_targets(bxs, cfg)

    return sample
