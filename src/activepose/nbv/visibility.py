"""Occlusion-aware prediction: the visible fraction of every estimated part from every candidate view.

The paper holds measurement quality constant over candidate views; in a bin a part hidden by its
neighbours (or by the bin wall) from a candidate gives little or nothing from there. Rendering the
current estimate of the bin (every estimated part at its estimated pose, plus the bin) at low
resolution gives, per candidate, the instance image; the visible fraction of a part is its visible
pixels over the pixels of its silhouette rendered alone — BOP's ``visib_fract``, predicted.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from activepose.errors import InputError
from activepose.geometry import camera

__all__ = ["VisibilityConfig", "VisibilityPredictor", "scene_image_size"]

_LOG = logging.getLogger(__name__)
_BIN_ID = 65535


@dataclass(frozen=True)
class VisibilityConfig:
    """How the estimated bin is rendered for visibility prediction."""

    scale: float = 0.25
    """Render resolution relative to the camera's (0.25: 160×120 for 640×480): visible fractions
    need few pixels, and render time grows with them."""
    width: int = 640
    """Full-resolution image width (px) the intrinsics refer to."""
    height: int = 480
    """Full-resolution image height (px)."""
    backend: str = "auto"
    """Renderer backend (``auto``, ``gl``, ``tiny``)."""
    bin: object | None = field(default=None)
    """``BinSpec`` of the bin to render as an occluder; ``None``: the synthetic default bin; ``False``: none."""


class VisibilityPredictor:
    """Renders the estimated bin; holds the renderer (a GL context) and the registered meshes."""

    def __init__(self, model, config: VisibilityConfig = VisibilityConfig()):
        from activepose.render import make_renderer
        from activepose.synth import BinSpec, bin_mesh

        if not 0 < config.scale <= 1:
            raise InputError(f"VisibilityConfig.scale must be in (0, 1], got {config.scale}")
        self.config = config
        self.w = max(8, int(round(config.width * config.scale)))
        self.h = max(8, int(round(config.height * config.scale)))
        self.renderer = make_renderer(config.backend, self.w, self.h, near=0.05, far=3.0)
        self._part = "part:" + model.model_hash
        if not self.renderer.has_mesh(self._part):
            self.renderer.add_mesh(self._part, model.mesh)
        self._bin = None
        if config.bin is not False:
            spec = BinSpec() if config.bin is None else config.bin
            self._bin = f"bin:{spec}"
            if not self.renderer.has_mesh(self._bin):
                self.renderer.add_mesh(self._bin, bin_mesh(spec), smooth_angle_deg=1.0)

    def predict(self, T_w_o: np.ndarray, T_w_c: np.ndarray, K: np.ndarray) -> np.ndarray:
        """Visible fractions ``(N, M)`` of parts at ``T_w_o (M, 4, 4)`` from cameras ``T_w_c (N, 4, 4)``,
        ``K (3, 3)`` or ``(N, 3, 3)`` at full resolution. 0 where a part is out of the frame."""
        from activepose.render import RenderItem

        T_w_o = np.asarray(T_w_o, float).reshape(-1, 4, 4)
        T_w_c = np.asarray(T_w_c, float).reshape(-1, 4, 4)
        N, M = len(T_w_c), len(T_w_o)
        K = np.broadcast_to(np.asarray(K, float), (N, 3, 3))
        out = np.zeros((N, M))
        if M == 0:
            return out
        sx, sy = self.w / self.config.width, self.h / self.config.height
        for n in range(N):
            Ks = camera.scale_K(K[n], sx, sy)
            T_c_w = np.linalg.inv(T_w_c[n])
            items = [RenderItem(self._part, T_c_w @ T, i + 1) for i, T in enumerate(T_w_o)]
            occluders = items + ([RenderItem(self._bin, T_c_w, _BIN_ID)] if self._bin else [])
            inst = self.renderer.render(Ks, occluders).instance
            ids = inst[(inst > 0) & (inst <= M)]
            vis = np.bincount(ids, minlength=M + 1)[1:]
            full = self.renderer.render_masks(Ks, items).reshape(M, -1).sum(axis=1)
            out[n] = np.where(full > 0, vis / np.maximum(full, 1), 0.0)
        return np.clip(out, 0.0, 1.0)

    def release(self) -> None:
        self.renderer.release()


def scene_image_size(scene) -> tuple[int, int]:
    """``(W, H)`` of a dataset scene's images, for :class:`VisibilityConfig`: the first image's, else (a
    scene stored without images, for simulated measurements) twice the principal point plus one."""
    try:
        H, W = scene.rgb(0).shape[:2]
    except (FileNotFoundError, OSError):
        K = np.asarray(scene.K, float).reshape(-1, 3, 3)[0]
        W, H = int(round(2 * K[0, 2] + 1)), int(round(2 * K[1, 2] + 1))
    return W, H
