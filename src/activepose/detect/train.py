"""Training of the centre-heatmap detector (the loop is :func:`activepose.nn.train.fit`)."""

from __future__ import annotations

import logging
import os

import torch

from ..data.bop import list_scenes
from ..nn.checkpoint import arch_dict, initial_state
from ..nn.datasets import as_datasets, training_part
from ..nn.train import TrainConfig, fit, split_scenes
from .centernet import CenterNet, CenterNetConfig, centernet_loss
from .data import FrameSet, build_frame_set, check_crop, frame_sampler

__all__ = ["train_detector"]

log = logging.getLogger(__name__)


def train_detector(dataset, checkpoint: str | os.PathLike, cfg: TrainConfig | None = None,
                   net_cfg: CenterNetConfig | None = None, part: str | None = None,
                   resume: bool = False, init: str | os.PathLike | None = None, crop: int | None = None) -> dict:
    """Train the detector on one BOP dataset or several (the last 10 % of each one's scenes held out, as
    for MEC-Net). ``init``: a weights file or detector checkpoint to start from; ignored when resuming.
    ``crop``: train on random windows of this size (network-input px, a multiple of 32) instead of
    whole frames (:func:`~activepose.detect.data.frame_sampler`)."""
    check_crop(crop)  # before the minutes spent loading the frames
    cfg = cfg or TrainConfig()
    net_cfg = net_cfg or CenterNetConfig()
    datasets = as_datasets(dataset)
    part, model_hash, parts = training_part(datasets, part)
    sets = []
    for d in datasets:
        tr, _ = split_scenes(len(list_scenes(d)))
        sets.append(build_frame_set(d, net_cfg, tr, progress=cfg.progress))
    frames = FrameSet(torch.cat([f.images for f in sets]), [b for f in sets for b in f.boxes])
    torch.manual_seed(cfg.seed)  # the initial weights: the same seed trains the same network
    model = CenterNet(net_cfg)
    meta = {"kind": "detector", "part": part, "model_hash": model_hash, "parts": parts, "arch": arch_dict(net_cfg),
            "crop": crop}
    if init is not None:
        model.load_state_dict(initial_state(init, "detector", meta["arch"], fresh=model.state_dict()))
        meta["init"] = str(init)
    torch.manual_seed(cfg.seed)
    sampler = frame_sampler(frames, cfg.batch, net_cfg, crop=crop)
    return fit(model, sampler, centernet_loss, cfg, checkpoint, meta, resume=resume)
