"""Renderers (RGB, metric depth, instance ids, camera-frame normals) and edge maps.

``make_renderer("auto")`` gives the moderngl/EGL backend where a GL context can be created and
falls back to pybullet's TinyRenderer otherwise. Both follow DESIGN §2 (OpenCV pinhole).
"""

from __future__ import annotations

import logging

from activepose.errors import InputError

from .edges import EdgeParams, edge_map_reference, edge_maps, outline_dense_edges
from .overlay import STATUS_COLORS, draw_overlay, pose_contours, save_overlay_grid
from .types import BACKGROUND_ID, Light, Material, RenderItem, RenderOutput

__all__ = [
    "BACKGROUND_ID",
    "STATUS_COLORS",
    "draw_overlay",
    "pose_contours",
    "save_overlay_grid",
    "EdgeParams",
    "Light",
    "Material",
    "RenderItem",
    "RenderOutput",
    "edge_map_reference",
    "edge_maps",
    "make_renderer",
    "outline_dense_edges",
]

log = logging.getLogger(__name__)


def make_renderer(backend: str = "auto", width: int = 640, height: int = 480, **kw):
    """A renderer of the named backend: ``"gl"`` (moderngl on EGL), ``"tiny"`` or ``"auto"``."""
    if backend not in ("auto", "gl", "tiny"):
        raise InputError(f"unknown renderer backend {backend!r}; choose 'auto', 'gl' or 'tiny'")
    if backend in ("auto", "gl"):
        from .gl import GLRenderer, RendererUnavailable

        try:
            return GLRenderer(width, height, **kw)
        except RendererUnavailable as e:
            if backend == "gl":
                raise
            log.warning("OpenGL renderer unavailable (%s); falling back to TinyRenderer", e)
    from .tiny import TinyRenderer

    return TinyRenderer(width, height, **kw)
