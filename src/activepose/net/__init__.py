"""Learned per-frame measurements: MEC-Net (mask, edge map, voted 2D centre with covariance).

Submodules import torch; this package loads them on first attribute access, so importing
``activepose.net`` (and ``activepose``) stays light.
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
    "CropSetConfig",
    "build_crop_set",
    "export_weights",
    "shipped_weights",
]

_LAZY = {
    "FramePredictor": "predictor",
    "Detection": "predictor",
    "MECNet": "mecnet",
    "MECNetConfig": "mecnet",
    "ResNetConfig": "resnet",
    "ResNetEncoder": "resnet",
    "VoteConfig": "voting",
    "vote": "voting",
    "TrainConfig": "train",
    "train_mecnet": "train",
    "CropSetConfig": "data",
    "build_crop_set": "data",
    "export_weights": "checkpoint",
    "shipped_weights": "checkpoint",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"activepose.net.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'activepose.net' has no attribute {name!r}")
