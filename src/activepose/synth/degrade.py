"""Camera effects applied to rendered images: exposure, tone curve, vignetting, blur, noise, JPEG, grey.

Real images of bins are taken through cheap lenses, with moving robots, by noisy sensors and often
stored as JPEG; a network trained on clean renders only learns the renderer. :func:`random_degradation`
draws the mix a training set needs ("train": most images mildly degraded, some strongly) or the mild
effects of the plain datasets ("basic"); :func:`apply_degradation` applies one draw.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageFilter

from activepose.errors import InputError

__all__ = ["DEGRADATION_STRENGTHS", "Degradation", "apply_degradation", "random_degradation"]

DEGRADATION_STRENGTHS = ("basic", "train")
"""Mixes of :func:`random_degradation`: mild sensor effects, or the wide mix for training."""


@dataclass(frozen=True)
class Degradation:
    """Camera effects on one image; the defaults change nothing."""

    noise_sigma: float = 0.0
    """Additive Gaussian noise, standard deviation in 8-bit levels."""
    blur_sigma_px: float = 0.0
    """Gaussian blur standard deviation, pixels (lens softness, demosaicing)."""
    motion_blur_px: float = 0.0
    """Length of a straight motion-blur streak, pixels (camera or robot moving during exposure)."""
    motion_angle_deg: float = 0.0
    """Direction of the streak in the image, degrees from the +x (column) axis towards +y (rows)."""
    defocus_px: float = 0.0
    """Radius of the defocus disc (circle of confusion), pixels."""
    jpeg_quality: int | None = None
    """JPEG compression round trip at this quality (1-95); None: none."""
    gain: float = 1.0
    """Exposure: multiplies the [0, 1] intensity before the tone curve (values above 1 saturate)."""
    gamma: float = 1.0
    """Tone curve exponent applied to the [0, 1] image after the gain."""
    vignetting: float = 0.0
    """Darkening of the image corners, 0 (none) to 1 (black corners), growing with the squared radius."""
    monochrome: bool = False
    """Grey output repeated on three channels (like ROBI's Ensenso)."""

    def __post_init__(self):
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 95:
            raise InputError(f"Degradation.jpeg_quality must be in 1..95 or None, got {self.jpeg_quality}")
        if not 0.0 <= self.vignetting <= 1.0:
            raise InputError(f"Degradation.vignetting must be in [0, 1], got {self.vignetting}")
        for name in ("noise_sigma", "blur_sigma_px", "motion_blur_px", "defocus_px"):
            if getattr(self, name) < 0:
                raise InputError(f"Degradation.{name} must be >= 0, got {getattr(self, name)}")
        if self.gain <= 0 or self.gamma <= 0:
            raise InputError(f"Degradation.gain and gamma must be > 0, got {self.gain}, {self.gamma}")


def random_degradation(rng: np.random.Generator, strength: str = "train",
                       monochrome: bool | None = None) -> Degradation:
    """A random :class:`Degradation`.

    ``strength``: ``"basic"``, mild effects (gain 0.7-1.35, gamma 0.8-1.25, blur <= 1 px, noise 0.5-6
    levels); ``"train"``, three images in four mildly degraded and one strongly (noise to 10 levels,
    motion blur to 6 px, defocus to 2 px, JPEG 40-95 now and then, gain 0.6-1.5, gamma 0.75-1.35,
    vignetting), 15 % grey. ``monochrome``: force grey (True) or colour (False); None: drawn
    (never grey under "basic").
    """
    if strength == "basic":
        # The draws (and their order) of the plain datasets: their images stay the same for a seed.
        gain, gamma = rng.uniform(0.7, 1.35), rng.uniform(0.8, 1.25)
        blur = rng.uniform(0.0, 1.0) if rng.uniform() < 0.7 else 0.0
        return Degradation(gain=gain, gamma=gamma, blur_sigma_px=blur, noise_sigma=rng.uniform(0.5, 6.0),
                           monochrome=bool(monochrome))
    if strength != "train":
        raise InputError(f"unknown degradation strength {strength!r}; choose one of {', '.join(DEGRADATION_STRENGTHS)}")
    strong = rng.uniform() < 0.25
    u = rng.uniform(size=5)  # whether each optional effect is on

    def some(i: int, share: float, lo: float, hi: float) -> float:
        value = rng.uniform(lo, hi)  # drawn whether used or not: one draw per effect whatever the dice say
        return value if u[i] < share else 0.0

    noise = rng.uniform(2.0, 10.0) if strong else rng.uniform(0.5, 4.0)
    blur = some(0, 0.6, 0.0, 1.0)
    motion = some(1, 0.6, 1.0, 6.0) if strong else some(1, 0.3, 0.0, 2.0)
    angle = rng.uniform(0.0, 180.0)
    defocus = some(2, 0.5, 0.5, 2.0) if strong else some(2, 0.2, 0.0, 0.8)
    quality = int(rng.integers(40, 81) if strong else rng.integers(70, 96))
    jpeg = quality if u[3] < (0.6 if strong else 0.3) else None
    vignetting = rng.uniform(0.2, 0.6) if strong else some(4, 0.5, 0.0, 0.4)
    gain, gamma = rng.uniform(0.6, 1.5), rng.uniform(0.75, 1.35)
    grey = rng.uniform() < 0.15
    return Degradation(noise_sigma=noise, blur_sigma_px=blur, motion_blur_px=motion, motion_angle_deg=angle,
                       defocus_px=defocus, jpeg_quality=jpeg, gain=gain, gamma=gamma, vignetting=vignetting,
                       monochrome=grey if monochrome is None else bool(monochrome))


def _line_kernel(length: float, angle_deg: float) -> np.ndarray:
    """Normalised streak of ``length`` px at ``angle_deg``, anti-aliased by bilinear splatting."""
    half = int(np.ceil(length / 2.0)) + 1
    k = np.zeros((2 * half + 1, 2 * half + 1))
    a = np.radians(angle_deg)
    t = np.linspace(-length / 2.0, length / 2.0, max(int(np.ceil(length * 8)), 2))
    x, y = half + t * np.cos(a), half + t * np.sin(a)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (y0 + dy, x0 + dx), w)
    return k / k.sum()


def _disc_kernel(radius: float) -> np.ndarray:
    """Normalised disc of ``radius`` px, its rim anti-aliased by 4x4 supersampling."""
    half = int(np.ceil(radius))
    s = (np.arange(4) + 0.5) / 4 - 0.5
    g = np.arange(-half, half + 1)
    yy = (g[:, None, None, None] + s[None, None, :, None]) ** 2
    xx = (g[None, :, None, None] + s[None, None, None, :]) ** 2
    k = (yy + xx <= max(radius, 0.5) ** 2).mean(axis=(2, 3))
    return k / k.sum()


def _convolve(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    from scipy.ndimage import convolve

    if x.ndim == 3:
        kernel = kernel[..., None]
    return convolve(x, kernel.astype(np.float32), mode="nearest")


def apply_degradation(rgb: np.ndarray, d: Degradation, rng: np.random.Generator) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 degraded by ``d`` (noise drawn from ``rng``): a new (H, W, 3) uint8 image.

    Order: grey, exposure and tone curve, Gaussian blur, vignetting, motion blur, defocus, noise, JPEG.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"apply_degradation: rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if d == Degradation():
        return rgb.copy()
    img = Image.fromarray(rgb).convert("L") if d.monochrome else Image.fromarray(rgb)
    # Exposure and tone curve as one lookup table on 8-bit values.
    lut = np.clip((np.arange(256) / 255.0 * d.gain), 0.0, 1.0) ** d.gamma * 255.0
    img = img.point((np.round(lut).astype(np.uint8).tolist()) * len(img.getbands()))
    if d.blur_sigma_px > 0:
        img = img.filter(ImageFilter.GaussianBlur(d.blur_sigma_px))
    x = np.asarray(img, dtype=np.float32)
    H, W = x.shape[:2]
    if d.vignetting > 0:
        yy, xx = np.ogrid[:H, :W]
        r2 = ((xx - (W - 1) / 2.0) ** 2 + (yy - (H - 1) / 2.0) ** 2) / (((W - 1) / 2.0) ** 2 + ((H - 1) / 2.0) ** 2)
        fall = (1.0 - d.vignetting * r2).astype(np.float32)
        x = x * (fall[..., None] if x.ndim == 3 else fall)
    if d.motion_blur_px > 0:
        x = _convolve(x, _line_kernel(d.motion_blur_px, d.motion_angle_deg))
    if d.defocus_px > 0:
        x = _convolve(x, _disc_kernel(d.defocus_px))
    x += d.noise_sigma * rng.standard_normal(size=x.shape, dtype=np.float32)
    out = np.clip(x + 0.5, 0, 255).astype(np.uint8)
    if d.jpeg_quality is not None:
        buf = io.BytesIO()
        Image.fromarray(out).save(buf, format="JPEG", quality=int(d.jpeg_quality))
        out = np.asarray(Image.open(io.BytesIO(buf.getvalue())))
    return np.repeat(out[..., None], 3, axis=2) if d.monochrome else out
