"""Domain randomisation: part materials, bin appearance, light and sensor effects.

The parts this library is for defeat depth sensors: shiny metal (sharp highlights that make false
edges) and transparent plastic or glass (the background shows through, bent). Materials are drawn
from those families; ``"random"`` mixes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageFilter

from ..render.types import Light, Material

__all__ = ["MATERIALS", "SensorParams", "random_part_material", "random_bin_material", "random_light",
           "random_sensor", "apply_sensor"]

MATERIALS = ("matte", "metal", "transparent", "random")


def random_part_material(kind: str, rng: np.random.Generator) -> Material:
    """A part material of family ``kind`` (one of :data:`MATERIALS`) with randomised parameters."""
    if kind not in MATERIALS:
        raise ValueError(f"unknown material {kind!r}; choose one of {', '.join(MATERIALS)}")
    if kind == "random":
        kind = str(rng.choice(["matte", "metal", "transparent"], p=[0.35, 0.45, 0.2]))
    if kind == "matte":
        base = rng.uniform(0.15, 0.9)
        tint = rng.uniform(-0.15, 0.15, 3)
        return Material(albedo=tuple(np.clip(base + tint, 0.02, 1.0)), specular=rng.uniform(0.02, 0.15),
                        shininess=rng.uniform(4, 24))
    if kind == "metal":
        base = rng.uniform(0.45, 0.9)
        tint = rng.uniform(-0.05, 0.05, 3)
        return Material(albedo=tuple(np.clip(base + tint, 0.0, 1.0)), specular=rng.uniform(0.6, 1.0),
                        shininess=rng.uniform(60, 400), metallic=rng.uniform(0.7, 1.0))
    return Material(albedo=tuple(np.clip(rng.uniform(0.85, 1.0) + rng.uniform(-0.08, 0.08, 3), 0, 1)),
                    specular=rng.uniform(0.5, 1.0), shininess=rng.uniform(100, 500),
                    transparency=rng.uniform(0.75, 0.95), refraction_px=rng.uniform(5, 20))


def random_bin_material(rng: np.random.Generator) -> Material:
    """Bin colours seen in factories (grey, blue, black, green, tan) with texture noise."""
    palette = np.array([[0.5, 0.5, 0.5], [0.15, 0.25, 0.55], [0.08, 0.08, 0.09],
                        [0.2, 0.4, 0.25], [0.6, 0.5, 0.35], [0.75, 0.75, 0.72]])
    c = palette[rng.integers(len(palette))] * rng.uniform(0.7, 1.3) + rng.uniform(-0.05, 0.05, 3)
    return Material(albedo=tuple(np.clip(c, 0.0, 1.0)), specular=rng.uniform(0.02, 0.3),
                    shininess=rng.uniform(4, 40), noise=rng.uniform(0.1, 0.6),
                    noise_scale_m=rng.uniform(0.004, 0.05))


def random_light(rng: np.random.Generator, T_w_c: np.ndarray) -> Light:
    """A point light above the bin (or beside the camera, like a ring light), in the camera frame."""
    if rng.uniform() < 0.3:
        p_c = rng.uniform(-0.1, 0.1, 3) * [1, 1, 0.2]
    else:
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.5
        p_w = d / np.linalg.norm(d) * rng.uniform(0.5, 1.5)
        p_c = (np.linalg.inv(T_w_c) @ np.r_[p_w, 1.0])[:3]
    return Light(position_c=tuple(p_c), intensity=rng.uniform(0.6, 1.4), ambient=rng.uniform(0.1, 0.4))


@dataclass(frozen=True)
class SensorParams:
    """Camera effects applied after rendering."""

    gain: float = 1.0
    """Exposure: multiplies linear intensity."""
    gamma: float = 1.0
    """Tone curve exponent applied to the [0, 1] image."""
    blur_sigma_px: float = 0.0
    """Gaussian blur (defocus, motion) standard deviation."""
    noise_sigma: float = 0.0
    """Additive Gaussian noise, in 8-bit grey levels."""
    monochrome: bool = False
    """Grey output repeated on three channels (like ROBI's Ensenso)."""


def random_sensor(rng: np.random.Generator, monochrome: bool = False) -> SensorParams:
    return SensorParams(gain=rng.uniform(0.7, 1.35), gamma=rng.uniform(0.8, 1.25),
                        blur_sigma_px=rng.uniform(0.0, 1.0) if rng.uniform() < 0.7 else 0.0,
                        noise_sigma=rng.uniform(0.5, 6.0), monochrome=monochrome)


def apply_sensor(rgb: np.ndarray, s: SensorParams, rng: np.random.Generator) -> np.ndarray:
    """Exposure, tone curve, blur, noise and optional monochrome on an (H, W, 3) uint8 image."""
    if s.monochrome:
        img = Image.fromarray(rgb).convert("L")
    else:
        img = Image.fromarray(rgb)
    # Exposure and tone curve as one lookup table on 8-bit values.
    lut = np.clip((np.arange(256) / 255.0 * s.gain), 0.0, 1.0) ** s.gamma * 255.0
    img = img.point((np.round(lut).astype(np.uint8).tolist()) * len(img.getbands()))
    if s.blur_sigma_px > 0:
        img = img.filter(ImageFilter.GaussianBlur(s.blur_sigma_px))
    x = np.asarray(img, dtype=np.float32)
    x += s.noise_sigma * rng.standard_normal(size=x.shape, dtype=np.float32)
    out = np.clip(x + 0.5, 0, 255).astype(np.uint8)
    return np.repeat(out[..., None], 3, axis=2) if s.monochrome else out
