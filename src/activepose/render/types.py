"""Value types shared by every renderer backend."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Material", "Light", "RenderItem", "RenderOutput", "BACKGROUND_ID"]

BACKGROUND_ID = 0
"""Instance id of pixels that see no item (instance ids of items must be > 0)."""


@dataclass(frozen=True)
class Material:
    """Surface appearance of one rendered item (Blinn-Phong plus an approximate transparency)."""

    albedo: tuple[float, float, float] = (0.6, 0.6, 0.6)
    """Diffuse colour, linear RGB in [0, 1]."""
    specular: float = 0.2
    """Weight of the specular highlight; shiny metal is near 1, matte plastic near 0.05."""
    shininess: float = 16.0
    """Blinn-Phong exponent; large values give small, sharp highlights (false edges on metal)."""
    metallic: float = 0.0
    """0 = dielectric (white highlights), 1 = metal (highlights tinted by the albedo, little diffuse)."""
    transparency: float = 0.0
    """0 = opaque; towards 1 the item shows the refracted background, Fresnel-weighted (T-ROBI-like)."""
    refraction_px: float = 12.0
    """Image-space offset (pixels at 640 px width) of the refracted background for transparent items."""
    noise: float = 0.0
    """Amplitude of procedural albedo noise (texture on bins and cardboard-like surfaces)."""
    noise_scale_m: float = 0.01
    """Spatial period of that noise, metres in the item's frame."""


@dataclass(frozen=True)
class Light:
    """One point light plus ambient term, position in the camera frame (metres)."""

    position_c: tuple[float, float, float] = (0.1, -0.2, 0.0)
    intensity: float = 1.0
    ambient: float = 0.25
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Linear RGB tint of the light (warm or cool lamps); white keeps every backend's plain shading."""


@dataclass(frozen=True)
class RenderItem:
    """A mesh placed in the camera frame. ``mesh_key`` names a mesh registered with the renderer."""

    mesh_key: str
    T_c_o: np.ndarray
    """(4, 4) object-to-camera transform, metres."""
    instance_id: int
    """Positive id written to the instance image (0 is background)."""
    material: Material = field(default_factory=Material)


@dataclass
class RenderOutput:
    """Everything one render pass produces, in OpenCV image convention (row 0 at the top)."""

    rgb: np.ndarray
    """(H, W, 3) uint8."""
    depth: np.ndarray
    """(H, W) float32 metric depth z along the optical axis (metres); 0 where nothing is seen."""
    instance: np.ndarray
    """(H, W) int32 instance id of the visible surface; :data:`BACKGROUND_ID` where nothing is seen."""
    normals: np.ndarray
    """(H, W, 3) float32 unit surface normals in the camera frame; 0 where nothing is seen."""
