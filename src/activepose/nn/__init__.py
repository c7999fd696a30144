"""Torch building blocks shared by MEC-Net (:mod:`activepose.net`) and the detector (:mod:`activepose.detect`):
convolution blocks, the ResNet encoder, the training loop, checkpoint files, the device and precision checks.

Submodules import torch; this package loads them on first attribute access.
"""

from __future__ import annotations

import importlib

__all__ = [
    "conv_bn_relu",
    "UpBlock",
    "ResNetConfig",
    "ResNetEncoder",
    "TrainConfig",
    "fit",
    "split_scenes",
    "GENERIC_PART",
    "dataset_part",
    "training_part",
    "atomic_save",
    "load_file",
    "initial_state",
    "bf16_is_native",
    "DEVICES",
    "resolve_device",
]

_LAZY = {
    "conv_bn_relu": "layers",
    "UpBlock": "layers",
    "ResNetConfig": "resnet",
    "ResNetEncoder": "resnet",
    "TrainConfig": "train",
    "fit": "train",
    "split_scenes": "train",
    "GENERIC_PART": "datasets",
    "dataset_part": "datasets",
    "training_part": "datasets",
    "atomic_save": "checkpoint",
    "load_file": "checkpoint",
    "initial_state": "checkpoint",
    "bf16_is_native": "precision",
    "DEVICES": "device",
    "resolve_device": "device",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"activepose.nn.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'activepose.nn' has no attribute {name!r}")
