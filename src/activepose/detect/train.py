"""Training of the centre-heatmap detector (the loop is :func:`activepose.net.train.fit`)."""

from __future__ import annotations

import logging
import os

import torch

from ..data.bop import list_scenes
from ..net.checkpoint import arch_dict
from ..net.data import dataset_part
from ..net.train import TrainConfig, fit, split_scenes
from .centernet import CenterNet, CenterNetConfig, centernet_loss
from .data import build_frame_set, frame_sampler

__all__ = ["train_detector"]

log = logging.getLogger(__name__)


def train_detector(dataset: str | os.PathLike, checkpoint: str | os.PathLike, cfg: TrainConfig | None = None,
                   net_cfg: CenterNetConfig | None = None, part: str | None = None,
                   resume: bool = False) -> dict:
    """Train the detector on a BOP dataset (the last 10 % of scenes held out, as for MEC-Net)."""
    cfg = cfg or TrainConfig()
    net_cfg = net_cfg or CenterNetConfig()
    ds_part, model_hash = dataset_part(dataset)
    part = part or ds_part
    if part is None:
        raise ValueError(f"{dataset}: no dataset_info.json naming the part; pass part=")
    if ds_part is not None and ds_part != part:
        raise ValueError(f"{dataset} holds part {ds_part!r}, not {part!r}")
    tr, _ = split_scenes(len(list_scenes(dataset)))
    frames = build_frame_set(dataset, net_cfg, tr, progress=cfg.progress)
    model = CenterNet(net_cfg)
    meta = {"kind": "detector", "part": part, "model_hash": model_hash, "arch": arch_dict(net_cfg)}
    torch.manual_seed(cfg.seed)
    return fit(model, frame_sampler(frames, cfg.batch, net_cfg), centernet_loss, cfg, checkpoint, meta, resume=resume)
