"""2D detectors of part instances behind one protocol (``detect(image) -> boxes, scores``).

The default is a centre-heatmap detector ("objects as points") on the project's ResNet. Torch is
imported on first attribute access only. YOLOv8 through ``ultralytics`` (the paper's detector) is the
optional extra ``activepose[yolo]`` (:mod:`activepose.detect.yolo`): it needs torchvision, so the CUDA
build of torch.
"""

from __future__ import annotations

import importlib

__all__ = ["Detector", "check_image", "CenterNet", "CenterNetConfig", "CenterNetDetector", "train_detector",
           "YoloDetector", "export_yolo_dataset", "train_yolo"]

_LAZY = {
    "Detector": "protocol",
    "check_image": "protocol",
    "CenterNet": "centernet",
    "CenterNetConfig": "centernet",
    "CenterNetDetector": "centernet",
    "train_detector": "train",
    "YoloDetector": "yolo",
    "export_yolo_dataset": "yolo",
    "train_yolo": "yolo",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"activepose.detect.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'activepose.detect' has no attribute {name!r}")
