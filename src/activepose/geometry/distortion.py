"""Lens distortion, OpenCV's model (``k1, k2, p1, p2[, k3]``): points, pixels and whole images.

Normalised image coordinates ``x = X / Z, y = Y / Z`` are distorted as in ``cv::projectPoints``::

    r² = x² + y²,  radial = 1 + k1 r² + k2 r⁴ + k3 r⁶
    x_d = x · radial + 2 p1 x y + p2 (r² + 2 x²)
    y_d = y · radial + p1 (r² + 2 y²) + 2 p2 x y

then mapped to pixels by the same ``K`` as the pinhole camera (:mod:`activepose.geometry.camera`, pixel
``(0, 0)`` the centre of the top-left pixel). ``dist`` is always one camera's coefficients (4 or 5 floats,
OpenCV's order) or ``None`` (no distortion); the points are batched ``(..., 2)`` / ``(..., 3)``. The rational
model (8 coefficients) and the thin-prism and tilt terms are not supported and are refused.

:func:`undistort_image` makes the pinhole image of a distorted one with the same ``K``, so that everything
after it works with the pinhole model; its sampling maps are cached per ``(K, dist, image size)``.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from activepose.errors import InputError

from .camera import check_K

__all__ = [
    "check_dist",
    "distort_normalized",
    "undistort_normalized",
    "project_points",
    "distort_pixels",
    "undistort_pixels",
    "undistort_image",
    "distort_image",
]

UNDISTORT_TOL = 1e-12
"""Residual (normalised units) below which :func:`undistort_normalized` stops refining a point."""
FAIL_TOL = 1e-6
"""Residual (normalised units) above which :func:`undistort_normalized` reports no inverse (NaN)."""


def check_dist(dist, where: str = "dist") -> np.ndarray | None:
    """One camera's distortion ``(k1, k2, p1, p2[, k3])`` → float ``(5,)`` (``k3 = 0`` when 4 are given), or
    ``None`` for ``None`` or all zeros. A ``(1, N)`` / ``(N, 1)`` array (OpenCV's) is accepted.

    Raises ``InputError`` naming ``where`` for another length (8, the rational model, included), NaN or
    infinite values and non-numeric entries."""
    if dist is None:
        return None
    if isinstance(dist, (str, bytes)):
        raise InputError(f"{where}: distortion must be 4 or 5 numbers (k1, k2, p1, p2[, k3]), got {dist!r:.80}")
    try:
        a = np.asarray(dist)
    except (TypeError, ValueError):  # ragged sequences
        raise InputError(f"{where}: distortion must be 4 or 5 numbers (k1, k2, p1, p2[, k3]), "
                         f"got {dist!r:.80}") from None
    if a.dtype.kind not in "iuf":  # strings, None, objects, booleans
        raise InputError(f"{where}: distortion coefficients must be numbers, got {dist!r:.80}")
    if a.ndim == 2 and 1 in a.shape:
        a = a.ravel()
    if a.ndim != 1:
        raise InputError(f"{where}: distortion must be a flat list of 4 or 5 numbers, got shape {a.shape}")
    if len(a) not in (4, 5):
        extra = " (8: the rational model, not supported)" if len(a) == 8 else ""
        raise InputError(f"{where}: distortion needs 4 or 5 coefficients (k1, k2, p1, p2[, k3]), got {len(a)}"
                         f"{extra}: {a.tolist()}")
    a = a.astype(float)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: distortion coefficients must be finite, got {a.tolist()}")
    out = np.zeros(5)
    out[: len(a)] = a
    return None if not np.any(out) else out


def _xy(xy, name: str) -> np.ndarray:
    xy = np.asarray(xy, dtype=float)
    if xy.ndim < 1 or xy.shape[-1] != 2:
        raise InputError(f"{name} must have shape (..., 2), got {xy.shape}")
    return xy


def _distort(x: np.ndarray, y: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy2 = 2.0 * x * y
    return x * radial + p1 * xy2 + p2 * (r2 + 2.0 * x * x), y * radial + p1 * (r2 + 2.0 * y * y) + p2 * xy2


def distort_normalized(xy: np.ndarray, dist) -> np.ndarray:
    """Distorted normalised coordinates ``(..., 2)`` of pinhole ones ``xy (..., 2)`` (OpenCV's forward model).
    ``dist`` ``None`` or all zeros: ``xy`` unchanged."""
    xy = _xy(xy, "xy")
    d = check_dist(dist)
    if d is None:
        return xy.copy()
    return np.stack(_distort(xy[..., 0], xy[..., 1], d), axis=-1)


def undistort_normalized(xy_d: np.ndarray, dist, iters: int = 5, newton: int = 8) -> np.ndarray:
    """Pinhole normalised coordinates ``(..., 2)`` whose distortion is ``xy_d (..., 2)``: the inverse of
    :func:`distort_normalized`.

    ``iters`` fixed-point steps as ``cv::undistortPoints`` (5, its default count), then up to ``newton`` Newton
    steps on the forward model with its analytic Jacobian, per point until the residual
    ``|distort(x) − xy_d|`` is below :data:`UNDISTORT_TOL`. The fixed point alone is slow where the distortion
    is strong (k1 = −0.3 at a 640×480 corner with f = 600: an error of 2e-4, 0.1 px, after 5 steps, 4e-12
    after 20); with the Newton steps the residual is below 1e-12 wherever the model is one-to-one, so the
    error in ``x`` is at most that over the smallest singular value of the forward Jacobian (1e-15 to 1e-12
    over |x|, |y| <= 0.6 with |k1| <= 0.3). Where there is no such inverse (beyond the radius where the
    model folds back: det J <= 0, or a residual still above :data:`FAIL_TOL`) the result is NaN.
    """
    xy_d = _xy(xy_d, "xy_d")
    d = check_dist(dist)
    if d is None:
        return xy_d.copy()
    k1, k2, p1, p2, k3 = d
    x0, y0 = xy_d[..., 0], xy_d[..., 1]
    x, y = x0.copy(), y0.copy()
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for _ in range(int(iters)):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            icdist = np.where(radial > 0, 1.0 / radial, 1.0)
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x, y = (x0 - dx) * icdist, (y0 - dy) * icdist
        shape = x.shape
        x, y, x0, y0 = (np.ravel(a).copy() for a in (x, y, x0, y0))
        todo = np.arange(x.size)
        for _ in range(int(newton)):
            xs, ys = x[todo], y[todo]
            ex, ey = _residual(xs, ys, x0[todo], y0[todo], d)
            keep = ~(ex * ex + ey * ey <= UNDISTORT_TOL ** 2)
            todo, xs, ys, ex, ey = todo[keep], xs[keep], ys[keep], ex[keep], ey[keep]
            if todo.size == 0:
                break
            a, b, c = _jacobian(xs, ys, d)
            det = a * c - b * b
            x[todo] = xs - (c * ex - b * ey) / det
            y[todo] = ys - (a * ey - b * ex) / det
        ex, ey = _residual(x[todo], y[todo], x0[todo], y0[todo], d)
        bad = np.zeros(x.size, bool)
        bad[todo[~(ex * ex + ey * ey <= FAIL_TOL ** 2)]] = True
        a, b, c = _jacobian(x, y, d)
        bad |= ~(a * c - b * b > 0)
    x[bad] = np.nan
    y[bad] = np.nan
    return np.stack([x.reshape(shape), y.reshape(shape)], axis=-1)


def _residual(x, y, x0, y0, d) -> tuple[np.ndarray, np.ndarray]:
    fx, fy = _distort(x, y, d)
    return fx - x0, fy - y0


def _jacobian(x: np.ndarray, y: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(∂x_d/∂x, ∂x_d/∂y = ∂y_d/∂x, ∂y_d/∂y)`` of the forward model (the Jacobian is symmetric)."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    a = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
    b = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
    c = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
    return a, b, c


def _to_pixels(K: np.ndarray, xy: np.ndarray) -> np.ndarray:
    u = K[..., 0, 0] * xy[..., 0] + K[..., 0, 1] * xy[..., 1] + K[..., 0, 2]
    v = K[..., 1, 1] * xy[..., 1] + K[..., 1, 2]
    return np.stack([u, v], axis=-1)


def _to_normalized(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    # K is upper triangular: back-substitution, no inverse.
    y = (uv[..., 1] - K[..., 1, 2]) / K[..., 1, 1]
    x = (uv[..., 0] - K[..., 0, 2] - K[..., 0, 1] * y) / K[..., 0, 0]
    return np.stack([x, y], axis=-1)


def project_points(P_c: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    """Pixels ``(..., 2)`` of camera-frame points ``P_c (..., 3)`` (metres, ``z > 0``) through the distorted
    camera ``K (3, 3)``, ``dist``: ``cv::projectPoints`` with zero rotation and translation."""
    P_c = np.asarray(P_c, dtype=float)
    if P_c.ndim < 1 or P_c.shape[-1] != 3:
        raise InputError(f"P_c must have shape (..., 3), got {P_c.shape}")
    behind = ~(P_c[..., 2] > 0.0)
    if np.any(behind):
        raise InputError(f"{int(np.count_nonzero(behind))} of {behind.size} points are behind the camera (z <= 0)")
    K = check_K(K)
    return _to_pixels(K, distort_normalized(P_c[..., :2] / P_c[..., 2:3], dist))


def distort_pixels(uv: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    """Where pinhole pixels ``uv (..., 2)`` of the camera ``K (3, 3)`` land in its distorted image ``(..., 2)``."""
    K = check_K(K)
    return _to_pixels(K, distort_normalized(_to_normalized(K, _xy(uv, "uv")), dist))


def undistort_pixels(uv: np.ndarray, K: np.ndarray, dist, iters: int = 5, newton: int = 8) -> np.ndarray:
    """Pinhole pixels ``(..., 2)`` of distorted ones ``uv (..., 2)`` (the inverse of :func:`distort_pixels`;
    accuracy and NaNs as :func:`undistort_normalized`)."""
    K = check_K(K)
    return _to_pixels(K, undistort_normalized(_to_normalized(K, _xy(uv, "uv")), dist, iters, newton))


class _Map:
    """A bilinear resampling of an ``(H, W)`` image: four flat source indices and weights per output pixel
    (weights 0 where the source lies outside the image)."""

    def __init__(self, src_uv: np.ndarray, H: int, W: int):
        u, v = src_uv[..., 0].ravel(), src_uv[..., 1].ravel()
        # The image covers [-0.5, W - 0.5]: samples in its outer half pixel take the edge pixel.
        inside = (u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)
        u = np.clip(np.where(inside, u, 0.0), 0.0, W - 1.0)
        v = np.clip(np.where(inside, v, 0.0), 0.0, H - 1.0)
        u0 = np.minimum(np.floor(u), W - 2).astype(np.int64) if W > 1 else np.zeros(u.shape, np.int64)
        v0 = np.minimum(np.floor(v), H - 2).astype(np.int64) if H > 1 else np.zeros(v.shape, np.int64)
        fu, fv = (u - u0).astype(np.float32), (v - v0).astype(np.float32)
        du, dv = int(W > 1), W * int(H > 1)
        i00 = (v0 * W + u0).astype(np.intp)  # int32 would halve the memory but numpy converts it at every gather
        self.index = np.stack([i00, i00 + du, i00 + dv, i00 + dv + du])
        """``(4, H·W)`` flat indices of each output pixel's four source pixels."""
        m = inside.astype(np.float32)
        self.weight = np.stack([(1 - fu) * (1 - fv) * m, fu * (1 - fv) * m, (1 - fu) * fv * m, fu * fv * m])
        """``(4, H·W)`` float32 bilinear weights."""
        self.shape = (H, W)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        H, W = self.shape
        out = np.empty(image.shape, image.dtype)
        planes = image.reshape(H, W, -1)
        work = np.float64 if image.dtype == np.float64 else np.float32
        # One channel at a time: gathers from a contiguous plane are 1.5x faster than of (H·W, C) rows.
        for ch in range(planes.shape[2]):
            p = np.ascontiguousarray(planes[..., ch]).ravel()
            acc = np.multiply(p[self.index[0]], self.weight[0], dtype=work)
            for idx, w in zip(self.index[1:], self.weight[1:], strict=True):
                acc += p[idx] * w
            if image.dtype.kind in "iu":
                info = np.iinfo(image.dtype)
                np.clip(np.rint(acc, out=acc), info.min, info.max, out=acc)
            out.reshape(H, W, -1)[..., ch] = acc.reshape(H, W)
        return out


_MAPS: OrderedDict[tuple, _Map] = OrderedDict()
_MAPS_LOCK = threading.Lock()
MAP_CACHE_SIZE = 4
"""Sampling maps kept (about 15 MB each at 640×480): a robot's images come from one or two cameras."""


def _map(kind: str, K: np.ndarray, d: np.ndarray, H: int, W: int) -> _Map:
    key = (kind, K.tobytes(), d.tobytes(), H, W)
    with _MAPS_LOCK:
        got = _MAPS.get(key)
        if got is not None:
            _MAPS.move_to_end(key)
            return got
    v, u = np.mgrid[0:H, 0:W].astype(float)
    grid = np.stack([u, v], axis=-1)
    src = distort_pixels(grid, K, d) if kind == "undistort" else undistort_pixels(grid, K, d)
    m = _Map(src, H, W)
    with _MAPS_LOCK:
        _MAPS[key] = m
        while len(_MAPS) > MAP_CACHE_SIZE:
            _MAPS.popitem(last=False)
    return m


def _check_K1(K, where: str) -> np.ndarray:
    K = check_K(K, f"{where}: K")
    if K.shape != (3, 3):
        raise InputError(f"{where}: K must have shape (3, 3), got {K.shape}")
    return K


def _check_image(image, where: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim not in (2, 3) or image.shape[0] < 1 or image.shape[1] < 1:
        raise InputError(f"{where}: expected an (H, W) or (H, W, C) image, got shape {image.shape}")
    if image.dtype.kind not in "iuf":
        raise InputError(f"{where}: expected integer or float pixels, got {image.dtype}")
    return image


def undistort_image(image: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    """The pinhole image, same ``K``, of a distorted ``image (H, W[, C])`` (uint8 or float; same shape and dtype
    out): output pixel ``p`` is the bilinear sample of the input at ``distort_pixels(p)``, 0 where that falls
    outside it. ``dist`` ``None`` or all zeros: a copy of the input."""
    image = _check_image(image, "undistort_image")
    d = check_dist(dist)
    if d is None:
        return image.copy()
    return _map("undistort", _check_K1(K, "undistort_image"), d, *image.shape[:2])(image)


def distort_image(image: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    """The distorted image, same ``K``, of a pinhole ``image (H, W[, C])``: output pixel ``p_d`` samples the
    input at ``undistort_pixels(p_d)`` (0 outside it): test images of a distorted camera from pinhole renders."""
    image = _check_image(image, "distort_image")
    d = check_dist(dist)
    if d is None:
        return image.copy()
    return _map("distort", _check_K1(K, "distort_image"), d, *image.shape[:2])(image)
