"""The compiled kernel of :func:`activepose.pipeline.maps.ridges`, at module top level (numba's on-disk cache
loads a module global; see :mod:`activepose.match._compiled`). Importing this module imports numba; ``maps``
imports it on first use. Its arithmetic is that of :func:`~activepose.pipeline.maps.ridges_reference` (scipy's
Gaussian filter and map_coordinates, numpy's gradients), step by step and in the same precisions, so the ridges
are the same pixels; the tests compare the two."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _reflect(i, n):  # pragma: no cover - compiled; scipy.ndimage's 'reflect' (d c b a | a b c d | d c b a), |i| < 2n
    if i < 0:
        return -i - 1
    if i >= n:
        return 2 * n - i - 1
    return i


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _dy(a, y, x):  # pragma: no cover - compiled; np.gradient (edge_order 1) of a (H >= 2, W) along axis 0 at (y, x)
    H = a.shape[0]
    if y == 0:
        return a[1, x] - a[0, x]
    if y == H - 1:
        return a[H - 1, x] - a[H - 2, x]
    return (a[y + 1, x] - a[y - 1, x]) / np.float32(2.0)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _dx(a, y, x):  # pragma: no cover - compiled; the same along axis 1
    W = a.shape[1]
    if x == 0:
        return a[y, 1] - a[y, 0]
    if x == W - 1:
        return a[y, W - 1] - a[y, W - 2]
    return (a[y, x + 1] - a[y, x - 1]) / np.float32(2.0)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def ridges_kernel(edge, threshold, w, out):  # pragma: no cover - compiled; maps.ridges_reference
    # edge (H, W) float32 with H, W > the filter's radius; w (2r + 1,) float64 Gaussian weights; out (H, W) float32.
    H, W = edge.shape
    r = (w.shape[0] - 1) // 2
    tmp = np.empty((H, W), np.float32)
    e = np.empty((H, W), np.float32)
    # correlate1d along axis 0, then axis 1, in float64 with the symmetric taps paired, stored in float32
    for y in range(H):
        for x in range(W):
            acc = w[r] * np.float64(edge[y, x])
            for j in range(1, r + 1):
                acc += (np.float64(edge[_reflect(y - j, H), x]) + np.float64(edge[_reflect(y + j, H), x])) * w[r + j]
            tmp[y, x] = acc
    for y in range(H):
        for x in range(W):
            acc = w[r] * np.float64(tmp[y, x])
            for j in range(1, r + 1):
                acc += (np.float64(tmp[y, _reflect(x - j, W)]) + np.float64(tmp[y, _reflect(x + j, W)])) * w[r + j]
            e[y, x] = acc
    gy = np.empty((H, W), np.float32)
    gx = np.empty((H, W), np.float32)
    for y in range(H):
        for x in range(W):
            gy[y, x] = _dy(e, y, x)
            gx[y, x] = _dx(e, y, x)
    for y in range(H):
        for x in range(W):
            out[y, x] = 0.0
            if not edge[y, x] > threshold:  # NaN too
                continue
            dyy = _dy(gy, y, x)
            dyx = _dx(gy, y, x)
            dxx = _dx(gx, y, x)
            # the Hessian's eigenvector of its smaller eigenvalue: the normal across a bright ridge
            half_tr = np.float32(0.5) * (dxx + dyy)
            lam = half_tr - np.float32(np.sqrt(max(half_tr * half_tr - (dxx * dyy - dyx * dyx), np.float32(0.0))))
            nx, ny = dyx, lam - dxx
            norm = np.float32(np.hypot(nx, ny))
            if norm < 1e-12:
                nx, ny = np.float32(1.0), np.float32(0.0)
            else:
                nx, ny = nx / norm, ny / norm
            if np.isnan(nx) or np.isnan(ny):  # NaN nearby: map_coordinates samples NaN there, never below the pixel
                continue
            top = True
            for sgn in (np.float32(1.0), np.float32(-1.0)):
                # map_coordinates, order 1, mode 'nearest': float32 coordinates, float64 weights, a float32 value
                yy = min(max(np.float64(np.float32(y) + sgn * ny), 0.0), H - 1.0)
                xx = min(max(np.float64(np.float32(x) + sgn * nx), 0.0), W - 1.0)
                y0, x0 = int(np.floor(yy)), int(np.floor(xx))
                y1, x1 = min(y0 + 1, H - 1), min(x0 + 1, W - 1)
                ty, tx = yy - y0, xx - x0
                v = (1 - ty) * ((1 - tx) * e[y0, x0] + tx * e[y0, x1]) + ty * ((1 - tx) * e[y1, x0] + tx * e[y1, x1])
                if not e[y, x] >= np.float32(v):
                    top = False
                    break
            if top:
                out[y, x] = 1.0
    return out
