"""The detector interface: anything with ``detect(image) -> (boxes, scores)`` can feed MEC-Net."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from activepose.errors import InputError

__all__ = ["Detector", "check_image"]


@runtime_checkable
class Detector(Protocol):
    """A 2D detector of the instances of one part."""

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W, 3) uint8`` -> ``boxes (N, 4)`` xyxy image pixels, ``scores (N,)`` in [0, 1],
        sorted by decreasing score; N may be 0."""
        ...


def check_image(image, size: tuple[int, int] | None = None) -> np.ndarray:
    """Validate an ``(H, W, 3) uint8`` image (and its ``(W, H)`` size if given); clear InputError otherwise."""
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"expected an (H, W, 3) RGB image, got shape {a.shape}")
    if a.dtype != np.uint8:
        raise InputError(f"expected a uint8 image, got {a.dtype}")
    if size is not None and (a.shape[1], a.shape[0]) != tuple(size):
        raise InputError(f"this network was trained on {size[0]}×{size[1]} images, got {a.shape[1]}×{a.shape[0]} "
                         "(resize the image and scale K accordingly)")
    return a
