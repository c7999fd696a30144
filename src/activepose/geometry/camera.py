"""OpenCV pinhole camera: projection, its Jacobian, back-projection and intrinsics helpers.

Conventions (DESIGN.md §2): camera frame x right, y down, z forward; ``K`` is 3×3,
``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``; pixel ``(0, 0)`` is the *centre* of the top-left
pixel, so an image of width ``W`` spans ``u ∈ [-0.5, W - 0.5]``. Points ``p_c`` are in the
camera frame, metres; pixels are ``(u, v) = (column, row)``. The skew ``s`` is accepted
everywhere though the project only produces ``s = 0``.

``K`` may be a single ``(3, 3)`` or a stack ``(..., 3, 3)`` whose leading dimensions broadcast
against those of the points.
"""

from __future__ import annotations

import math

import numpy as np

from activepose.errors import InputError

__all__ = [
    "check_K",
    "intrinsics",
    "scale_K",
    "project",
    "project_jacobian",
    "back_project",
    "pixel_rays",
]


def check_K(K: np.ndarray, name: str = "K") -> np.ndarray:
    """Return ``K`` (``(3, 3)``, or a stack ``(N, 3, 3)`` / ``(..., 3, 3)``) as floats after validating it.

    Requires finite entries, ``fx, fy > 0``, ``K[1, 0] == 0`` and last row ``[0, 0, 1]``;
    raises ``InputError`` naming ``name`` and the problem otherwise.
    """
    K = np.asarray(K, dtype=float)
    if K.ndim < 2 or K.shape[-2:] != (3, 3):
        raise InputError(f"{name} must have shape (3, 3) or (N, 3, 3), got {K.shape}")
    if K.ndim == 2:  # one matrix, checked on its nine floats (the hot paths check one K many times a view)
        (fx, _, _), (k10, fy, _), last = k = K.tolist()
        if all(map(math.isfinite, k[0] + k[1] + last)) and last == [0.0, 0.0, 1.0] and k10 == 0.0 \
                and fx > 0.0 and fy > 0.0:
            return K
    if not np.all(np.isfinite(K)):
        raise InputError(f"{name} (shape {K.shape}) contains NaN or infinite values")
    if np.any(K[..., 2, :] != np.array([0.0, 0.0, 1.0])):
        raise InputError(f"{name} (shape {K.shape}) last row must be [0, 0, 1], got {K[..., 2, :].tolist()}")
    if np.any(K[..., 1, 0] != 0.0):
        raise InputError(
            f"{name} (shape {K.shape}) must be upper triangular, K[1, 0] = {K[..., 1, 0].tolist()}"
        )
    if np.any(K[..., 0, 0] <= 0.0) or np.any(K[..., 1, 1] <= 0.0):
        raise InputError(
            f"{name} (shape {K.shape}) needs fx, fy > 0, got fx={K[..., 0, 0].tolist()}, "
            f"fy={K[..., 1, 1].tolist()}"
        )
    return K


def intrinsics(
    fx: float | np.ndarray,
    fy: float | np.ndarray,
    cx: float | np.ndarray,
    cy: float | np.ndarray,
    skew: float | np.ndarray = 0.0,
) -> np.ndarray:
    """Build ``K`` from focal lengths and principal point (pixels). Array arguments broadcast
    to a stack ``(..., 3, 3)``; scalars give ``(3, 3)``."""
    fx, fy, cx, cy, skew = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (fx, fy, cx, cy, skew)))
    K = np.zeros(fx.shape + (3, 3))
    K[..., 0, 0] = fx
    K[..., 0, 1] = skew
    K[..., 0, 2] = cx
    K[..., 1, 1] = fy
    K[..., 1, 2] = cy
    K[..., 2, 2] = 1.0
    return check_K(K)


def scale_K(K: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    """Intrinsics of the image resized by factors ``sx`` (width) and ``sy`` (height, default ``sx``).

    With pixel centres at integer coordinates, the image edge ``-0.5`` stays the edge, so
    ``cx' = (cx + 0.5) sx - 0.5`` (not ``cx sx``); focal lengths and skew scale linearly.
    ``K (3, 3)`` or ``(..., 3, 3)``.
    """
    K = check_K(K)
    sy = sx if sy is None else sy
    if not (sx > 0 and sy > 0):
        raise InputError(f"scale factors must be > 0, got sx={sx}, sy={sy}")
    out = K.copy()
    out[..., 0, 0] *= sx
    out[..., 0, 1] *= sx
    out[..., 1, 1] *= sy
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def _check_points(p_c: np.ndarray) -> np.ndarray:
    p_c = np.asarray(p_c, dtype=float)
    if p_c.ndim < 1 or p_c.shape[-1] != 3:
        raise InputError(f"p_c must have shape (..., 3), got {p_c.shape}")
    return p_c


def _check_in_front(z: np.ndarray) -> None:
    behind = ~(z > 0.0)  # NaN counts as behind, it would poison every later step the same way
    if np.any(behind):
        raise InputError(
            f"{int(np.count_nonzero(behind))} of {z.size} points are behind the camera (z <= 0); "
            "pass check=False to skip this test"
        )


def project(K: np.ndarray, p_c: np.ndarray, check: bool = True) -> np.ndarray:
    """Project camera-frame points ``p_c (..., 3)`` to pixels ``(..., 2)``.

    ``check=True`` validates ``K`` and raises ``InputError`` if any point has ``z <= 0``;
    ``check=False`` skips both, for inner loops on data already known to be valid.
    """
    p_c = _check_points(p_c)
    if check:
        K = check_K(K)
        _check_in_front(p_c[..., 2])
    else:
        K = np.asarray(K, dtype=float)
    # K's last row is [0, 0, 1], so the homogeneous scale is z itself.
    uv = np.einsum("...ij,...j->...i", K[..., :2, :], p_c)
    return uv / p_c[..., 2:3]


def project_jacobian(K: np.ndarray, p_c: np.ndarray, check: bool = True) -> np.ndarray:
    """Jacobian ``d(u, v)/d(p_c)`` of :func:`project`, shape ``(..., 2, 3)``.

    ``J = (K[:2, :] - uv ⊗ e_z) / z``. ``check`` as in :func:`project`.
    """
    p_c = _check_points(p_c)
    if check:
        K = check_K(K)
        _check_in_front(p_c[..., 2])
    else:
        K = np.asarray(K, dtype=float)
    z = p_c[..., 2, None, None]
    K2 = K[..., :2, :]
    uv = np.einsum("...ij,...j->...i", K2, p_c) / p_c[..., 2:3]
    J = np.broadcast_to(K2, uv.shape[:-1] + (2, 3)).copy()
    J[..., :, 2] -= uv
    return J / z


def _normalised_coords(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    # K is upper triangular: solve by back-substitution rather than forming K⁻¹ per call.
    y = (uv[..., 1] - K[..., 1, 2]) / K[..., 1, 1]
    x = (uv[..., 0] - K[..., 0, 2] - K[..., 0, 1] * y) / K[..., 0, 0]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def back_project(K: np.ndarray, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Camera-frame points ``(..., 3)`` at pixels ``uv (..., 2)`` with depth ``(...)``.

    ``depth`` is the z coordinate (as in depth images), not the distance along the ray.
    ``depth`` broadcasts against ``uv[..., 0]``.
    """
    K = check_K(K)
    uv = np.asarray(uv, dtype=float)
    if uv.ndim < 1 or uv.shape[-1] != 2:
        raise InputError(f"uv must have shape (..., 2), got {uv.shape}")
    depth = np.asarray(depth, dtype=float)
    try:
        np.broadcast_shapes(uv.shape[:-1], depth.shape)
    except ValueError:
        raise InputError(
            f"depth {depth.shape} does not broadcast with uv {uv.shape} minus its last axis"
        ) from None
    return _normalised_coords(K, uv) * depth[..., None]


def pixel_rays(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Unit viewing rays ``(..., 3)`` in the camera frame through pixels ``uv (..., 2)`` (z > 0)."""
    K = check_K(K)
    uv = np.asarray(uv, dtype=float)
    if uv.ndim < 1 or uv.shape[-1] != 2:
        raise InputError(f"uv must have shape (..., 2), got {uv.shape}")
    d = _normalised_coords(K, uv)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)
