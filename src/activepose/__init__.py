"""activepose: active multi-view 6D pose estimation of textureless, shiny and transparent parts in bins.

Heavy submodules (renderers, physics, networks) load on first use, so ``import activepose`` is light.
"""

from __future__ import annotations

import importlib

from activepose.errors import InputError

__version__ = "0.1.0"

_SUBPACKAGES = ("geometry", "objects", "render", "synth", "data", "match", "estimate", "evaluate", "net", "detect",
                "nbv", "pipeline")

__all__ = ["InputError", "ObjectModel", "builtin_part", "ActivePoseEstimator", *_SUBPACKAGES, "__version__"]

_LAZY = {
    "ObjectModel": ("activepose.objects", "ObjectModel"),
    "builtin_part": ("activepose.objects", "builtin_part"),
    "ActivePoseEstimator": ("activepose.pipeline", "ActivePoseEstimator"),
}


def __getattr__(name: str):
    if name in _LAZY:
        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    if name in _SUBPACKAGES:
        return importlib.import_module(f"activepose.{name}")
    raise AttributeError(f"module 'activepose' has no attribute {name!r}")
