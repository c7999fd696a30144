"""Canonical re-crop of an edge map around a translation estimate, and the viewing-ray correction.

Given ``t_c_o = [x_s, y_s, z_s]``, the paper (§3.3.1) crops a square of side
``l_s = (z_r / z_s) · l_r`` around ``π(t_c_o)`` and resizes it to ``l_r``: the part then has the
size of its templates. Here the template camera's focal length ``f_t`` need not equal the image's
``f``, so ``l_s = (z_r / z_s) · (f / f_t) · l_r`` (per axis with ``fx``, ``fy``); for ``f = f_t``
it is the paper's formula.

The templates see the part on their optical axis; a part at ``t_c_o`` off the axis is seen along
another ray, and LINE-2D's answer is the orientation relative to a camera looking along that ray
(DESIGN §4). :func:`ray_rotation` is the rotation ``R_ray`` taking the optical axis onto that ray
(the smallest one, so the virtual camera keeps the image's "up"), and ``R_c_o = R_ray · R_template``.

Two warps (``warp=``):

* ``"scale"``: the paper's axis-aligned crop (a scaled window of the image). Near the image corners
  it is only a first-order picture of the virtual camera: the part is stretched radially by
  ``1 / cos θ`` (θ the ray's angle to the axis).
* ``"homography"`` (default): every RoI pixel is the image of its ray in the virtual camera
  ``R_ray`` with focal ``f_t · |t| / z_r`` — exactly what a camera looking at the part from its
  distance along the ray would see, up to the small change of perspective between ``|t|`` and ``z_r``.

Pixels outside the image read 0 (no edge): a part at the border is matched on what is visible.
When the RoI is coarser than the image (a near part), the edge map is first max-filtered so thin
edges survive the resampling.
"""

from __future__ import annotations

import functools
import logging

import numpy as np
from scipy import ndimage

from activepose.errors import InputError

from ..geometry import so3
from ..geometry.camera import check_K

__all__ = ["canonical_side", "ray_rotation", "crop_edge_roi", "check_translation", "warp_reference", "WARPS"]

log = logging.getLogger(__name__)

WARPS = ("homography", "scale")


def check_translation(t_c_o) -> np.ndarray:
    t = np.asarray(t_c_o, dtype=float)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise InputError(f"t_c_o must be a finite (3,) translation in metres, got {t_c_o!r}")
    if not t[2] > 0:
        raise InputError(f"t_c_o must lie in front of the camera (z > 0), got z = {t[2]}")
    return t


def canonical_side(t_c_o: np.ndarray, K: np.ndarray, z_r: float, roi_size: int, focal_t: float) -> np.ndarray:
    """``(2,)`` image-pixel side (x, y) of the square that holds the canonical RoI: ``l_r z_r f / (z_s f_t)``."""
    t = check_translation(t_c_o)
    K = check_K(K)
    return roi_size * (z_r / t[2]) * np.array([K[0, 0], K[1, 1]]) / focal_t


def ray_rotation(t_c_o: np.ndarray) -> np.ndarray:
    """``(3, 3)`` smallest rotation taking the optical axis ``e_z`` onto ``t_c_o / |t_c_o|``."""
    return _ray_rotation(*check_translation(t_c_o).tolist()).copy()


@functools.lru_cache(maxsize=256)
def _ray_rotation(x: float, y: float, z: float) -> np.ndarray:
    # Cached (read-only) per translation: an orientation estimate asks for it twice, its crop and its answer.
    t = np.array([x, y, z])
    r = t / np.linalg.norm(t)
    axis = np.cross([0.0, 0.0, 1.0], r)
    s = np.linalg.norm(axis)
    R = np.eye(3) if s < 1e-12 else so3.exp(axis / s * np.arctan2(s, r[2]))
    R.flags.writeable = False
    return R


def _sample_bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img (H, W)`` at pixel coordinates ``u, v`` (same shape); 0 outside."""
    H, W = img.shape
    Wp = W + 3
    # A ring of zeros (two on the far sides): outside reads 0, and the +1 neighbours stay in the array.
    pad = np.zeros((H + 3, Wp), np.float32)
    pad[1:H + 1, 1:W + 1] = img
    flat = pad.reshape(-1)
    # Clipped onto the ring, a coordinate far outside has weight only on zeros.
    x = np.clip(u + 1.0, 0.0, W + 1.0)
    y = np.clip(v + 1.0, 0.0, H + 1.0)
    x0 = x.astype(np.int64)  # x, y >= 0: truncation is floor
    y0 = y.astype(np.int64)
    fx = (x - x0).astype(np.float32)
    fy = (y - y0).astype(np.float32)
    i00 = y0 * Wp + x0
    top = flat[i00] + fx * (flat[i00 + 1] - flat[i00])
    bot = flat[i00 + Wp] + fx * (flat[i00 + Wp + 1] - flat[i00 + Wp])
    return top + fy * (bot - top)


def crop_edge_roi(edge_map: np.ndarray, t_c_o: np.ndarray, K: np.ndarray, z_r: float, roi_size: int,
                  focal_t: float, warp: str = "homography") -> np.ndarray:
    """The canonical ``(roi_size, roi_size)`` float32 edge RoI of a part at ``t_c_o`` (see module doc).

    Args:
        edge_map: ``(H, W)`` edge map of the whole image, bool or float in [0, 1].
        t_c_o: ``(3,)`` translation estimate (m), camera frame.
        K: ``(3, 3)`` image intrinsics.
        z_r, roi_size, focal_t: the template bank's canonical distance, RoI side and focal length.
    """
    if warp not in WARPS:
        raise InputError(f"warp must be one of {WARPS}, got {warp!r}")
    edge = np.asarray(edge_map)
    if edge.ndim != 2:
        raise InputError(f"edge_map must be (H, W), got shape {edge.shape}")
    t = check_translation(t_c_o)
    K = check_K(K)
    H, W = edge.shape
    c = (roi_size - 1) / 2.0
    side = canonical_side(t, K, z_r, roi_size, focal_t)
    step = side / roi_size  # image pixels per RoI pixel
    if warp == "scale":
        uc, vc = K[0, 0] * t[0] / t[2] + K[0, 2], K[1, 1] * t[1] / t[2] + K[1, 2]
        Hm = np.array([[step[0], 0.0, uc], [0.0, step[1], vc], [0.0, 0.0, 1.0]])
    else:
        # Homography of the virtual camera: image pixel ~ K R_ray K_v⁻¹ (RoI pixel), K_v centred on the RoI.
        f_v = focal_t * np.linalg.norm(t) / z_r
        Hm = K @ _ray_rotation(*t.tolist()) @ np.diag([1.0 / f_v, 1.0 / f_v, 1.0])
    # RoI-centred pixel coordinates -> image pixels: (u, v) = (Hm[:2] @ g) / (Hm[2] @ g), g = (x - c, y - c, 1).
    corners = np.array([[-c, -c, 1.0], [c, -c, 1.0], [-c, c, 1.0], [c, c, 1.0]]) @ Hm.T
    if np.any(corners[:, 2] <= 1e-9):  # w is affine in the RoI, so positive at the corners means everywhere
        raise InputError("the canonical RoI reaches behind the camera; t_c_o is too far off-axis")
    uv = corners[:, :2] / corners[:, 2:]
    # Only the image window the RoI reads is filtered and sampled (cheap for a small part).
    x0 = int(np.clip(np.floor(uv[:, 0].min()) - 2, 0, W))
    x1 = int(np.clip(np.ceil(uv[:, 0].max()) + 3, 0, W))
    y0 = int(np.clip(np.floor(uv[:, 1].min()) - 2, 0, H))
    y1 = int(np.clip(np.ceil(uv[:, 1].max()) + 3, 0, H))
    if x1 <= x0 or y1 <= y0:
        return np.zeros((roi_size, roi_size), np.float32)
    sub = edge[y0:y1, x0:x1].astype(np.float32)
    k = int(np.floor(step.max()))
    if k >= 2:  # a RoI pixel covers several image pixels: keep 1-px lines from falling between samples
        sub = ndimage.maximum_filter(sub, size=k, mode="constant")
    Hs = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ Hm  # into the window's pixels
    kern = _warp_kernel()
    if kern is None:  # pragma: no cover
        return warp_reference(sub, Hs, roi_size)
    out = np.empty((roi_size, roi_size), np.float32)
    kern(np.ascontiguousarray(sub), Hs, float(c), out)
    return out


def warp_reference(img: np.ndarray, Hm: np.ndarray, roi_size: int) -> np.ndarray:
    """``(roi_size, roi_size)`` bilinear samples of ``img`` at ``Hm``'s images of the RoI-centred pixel
    grid (plain numpy, the compiled warp's reference); 0 outside ``img``."""
    c = (roi_size - 1) / 2.0
    g = np.arange(roi_size, dtype=np.float64) - c
    gx, gy = g[None, :], g[:, None]
    w = Hm[2, 0] * gx + Hm[2, 1] * gy + Hm[2, 2]
    u = (Hm[0, 0] * gx + Hm[0, 1] * gy + Hm[0, 2]) / w
    v = (Hm[1, 0] * gx + Hm[1, 1] * gy + Hm[1, 2]) / w
    return _sample_bilinear(img, u, v)


_WARP = None
_WARP_TRIED = False


def _warp_kernel():
    global _WARP, _WARP_TRIED
    if _WARP_TRIED:
        return _WARP
    _WARP_TRIED = True
    try:
        from . import _compiled
    except ImportError:  # pragma: no cover
        return None
    _WARP = _compiled.warp
    return _WARP
