"""A detection's maps as the front end keeps them: the edge map's ridges, the mask's outline, the part's silhouette
points, and the stored window of a map (full maps are 1.2 MB each at 640×480)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from activepose.render.edges import outline_dense_edges

__all__ = ["mask_outline", "ridges", "ridges_reference", "silhouette_points"]


@dataclass
class _Edge:
    """A detection's edge map stored as its non-zero window (full maps are 1.2 MB each at 640×480)."""

    y0: int
    x0: int
    patch: np.ndarray

    @classmethod
    def of(cls, edge: np.ndarray, thin: bool = False, threshold: float = 0.3, floor: float = 0.1,
           dense_radius_px: float = 0.0, origin: tuple[int, int] = (0, 0)) -> tuple[_Edge, float]:
        """The stored edge map of ``edge (h, w)``, a window of an image whose top-left pixel is at row, column
        ``origin`` (a full image by default; zero outside it), and its intensity: the mean probability of its
        pixels above ``floor`` (0 without any). ``thin``: ridges above ``threshold``, with regions denser than
        ``dense_radius_px`` outlined (see :class:`FrontEndConfig`); else the probability."""
        rows, cols = np.flatnonzero(edge.any(1)), np.flatnonzero(edge.any(0))
        if len(rows) == 0:
            return cls(0, 0, np.zeros((0, 0), np.float32)), 0.0
        patch = edge[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        on = patch[patch > floor]
        inten = float(on.mean()) if len(on) else 0.0
        y0, x0 = int(rows[0]) + int(origin[0]), int(cols[0]) + int(origin[1])
        if not thin:
            return cls(y0, x0, patch.copy()), inten
        out = ridges(patch, threshold)
        if dense_radius_px > 0:
            out = outline_dense_edges(patch, dense_radius_px, 0.5, out).astype(np.float32)
        return cls(y0, x0, out), inten

    def full(self, H: int, W: int) -> np.ndarray:
        out = np.zeros((H, W), np.float32)
        h, w = self.patch.shape
        out[self.y0:self.y0 + h, self.x0:self.x0 + w] = self.patch
        return out


def mask_outline(mask: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """``(H, W)`` float32 0/1 outline of a mask probability ``(H, W)``: its pixels above ``threshold`` with a
    4-neighbour at or below it (or outside the map), one pixel wide like :func:`ridges`' lines."""
    from scipy import ndimage

    on = np.asarray(mask) > threshold
    return (on & ~ndimage.binary_erosion(on, border_value=0)).astype(np.float32)


def silhouette_points(model, n: int = 3000) -> np.ndarray:
    """``(n, 3)`` surface points of ``model`` (object frame, m) whose splat is its silhouette."""
    from activepose.objects.model import sample_surface_points

    return sample_surface_points(model.mesh, n)


def ridges(edge: np.ndarray, threshold: float = 0.3, sigma: float = 0.7) -> np.ndarray:
    """``(H, W)`` float32 0/1 ridge lines of an edge probability map ``(H, W)``: pixels above ``threshold``
    that are maxima of the smoothed map along its direction of strongest (most negative) curvature. The compiled
    kernel (:func:`~activepose.pipeline._compiled.ridges_kernel`, the same pixels as :func:`ridges_reference`,
    about 5× faster on a detection's window), or the reference for a map no larger than the filter."""
    edge = np.asarray(edge, np.float32)
    radius = int(4.0 * sigma + 0.5)  # gaussian_filter's, truncated at 4 σ
    kern = _ridges_kernel()
    if kern is None or edge.ndim != 2 or not sigma > 0 or min(edge.shape) <= radius:
        return ridges_reference(edge, threshold, sigma)
    x = np.arange(-radius, radius + 1)
    w = np.exp(-0.5 / sigma ** 2 * x ** 2)
    return kern(np.ascontiguousarray(edge), float(threshold), w / w.sum(), np.empty(edge.shape, np.float32))


def _ridges_kernel():
    try:
        from . import _compiled
    except ImportError:  # pragma: no cover
        return None
    return _compiled.ridges_kernel


def ridges_reference(edge: np.ndarray, threshold: float = 0.3, sigma: float = 0.7) -> np.ndarray:
    """:func:`ridges` with scipy and numpy (the reference). A map one pixel high or wide has no curvature across
    it: no ridges."""
    from scipy import ndimage

    if min(np.shape(edge)) < 2:
        return np.zeros(np.shape(edge), np.float32)

    e = ndimage.gaussian_filter(np.asarray(edge, np.float32), sigma)
    gy, gx = np.gradient(e)
    dyy, dyx = np.gradient(gy)
    _, dxx = np.gradient(gx)
    # Eigenvector of the Hessian for its smaller eigenvalue: the normal across a bright ridge.
    half_tr = 0.5 * (dxx + dyy)
    lam = half_tr - np.sqrt(np.maximum(half_tr ** 2 - (dxx * dyy - dyx ** 2), 0.0))
    nx, ny = dyx, lam - dxx
    norm = np.hypot(nx, ny)
    flat = norm < 1e-12
    nx = np.where(flat, 1.0, nx / np.where(flat, 1.0, norm))
    ny = np.where(flat, 0.0, ny / np.where(flat, 1.0, norm))
    yy, xx = np.mgrid[: e.shape[0], : e.shape[1]].astype(np.float32)
    ahead = ndimage.map_coordinates(e, [yy + ny, xx + nx], order=1, mode="nearest")
    behind = ndimage.map_coordinates(e, [yy - ny, xx - nx], order=1, mode="nearest")
    return ((e >= ahead) & (e >= behind) & (edge > threshold)).astype(np.float32)
