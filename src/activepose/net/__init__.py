"""Learned per-frame measurements: MEC-Net (mask, edge map, voted 2D centre with covariance), the weights
files, and :class:`FramePredictor`, which runs a detector (:mod:`activepose.detect`) and MEC-Net on a frame.

Layers: :mod:`activepose.nn` (shared blocks, ResNet, training loop, checkpoint files) is below
:mod:`activepose.detect`, which is below this package. Submodules import torch; this package loads them on
first attribute access, so importing ``activepose.net`` (and ``activepose``) stays light.
"""

from __future__ import annotations

import importlib

__all__ = [
    "FramePredictor",
    "Detection",
    "MECNet",
    "MECNetConfig",
    "ResNetConfig",
    "ResNetEncoder",
    "VoteConfig",
    "vote",
    "TrainConfig",
    "train_mecnet",
    "calibrate_checkpoint",
    "CropSetConfig",
    "build_crop_set",
    "dataset_part",
    "GENERIC_PART",
    "export_weights",
    "shipped_weights",
    "default_weights",
]

_LAZY = {
    "FramePredictor": "activepose.net.predictor",
    "Detection": "activepose.net.predictor",
    "MECNet": "activepose.net.mecnet",
    "MECNetConfig": "activepose.net.mecnet",
    "ResNetConfig": "activepose.nn.resnet",
    "ResNetEncoder": "activepose.nn.resnet",
    "VoteConfig": "activepose.net.voting",
    "vote": "activepose.net.voting",
    "TrainConfig": "activepose.nn.train",
    "train_mecnet": "activepose.net.train",
    "calibrate_checkpoint": "activepose.net.train",
    "CropSetConfig": "activepose.net.data",
    "build_crop_set": "activepose.net.data",
    "dataset_part": "activepose.nn.datasets",
    "GENERIC_PART": "activepose.nn.datasets",
    "export_weights": "activepose.net.checkpoint",
    "shipped_weights": "activepose.net.checkpoint",
    "default_weights": "activepose.net.checkpoint",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'activepose.net' has no attribute {name!r}")
