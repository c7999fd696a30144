"""Edge maps from rendered geometry: one definition for training targets and LINE-2D templates.

A pixel of instance ``i`` is an edge pixel when, towards one of its 4-neighbours,

* the neighbour belongs to another surface that lies *behind* it or to the background
  (the part's own silhouette; the border of the visible mask where an occluder is in front is the
  occluder's edge, not this part's, so it is left out), or
* the depth jumps by more than ``depth_jump_rel · z`` within the part (self-occlusion), or
* the surface normal turns by more than ``crease_deg`` (creases, the edges of a sheet-metal bend).

Both pixels of a crease are marked, which gives 2-px wide lines, about what a network can learn
to predict and what the gradient of a rendered template shows.

Creases closer together than the image resolves (a thread, knurling, ribs every millimetre) merge
into a filled region in which no line can be told apart; MEC-Net then predicts a plateau of edge
probability there, whose ridges are noise. :func:`outline_dense_edges` replaces every such region by
its outline (the part's silhouette across the thread), for the network's maps and the templates alike.
"""

from __future__ import annotations

import numpy as np

from activepose.config import check_fields
from activepose.errors import InputError

__all__ = ["EdgeParams", "edge_maps", "edge_map_reference", "outline_dense_edges"]

from dataclasses import dataclass


@dataclass(frozen=True)
class EdgeParams:
    """Thresholds of the edge definition."""

    crease_deg: float = 35.0
    """A normal turning by more than this between neighbouring pixels is a crease edge."""
    depth_jump_rel: float = 0.02
    """Relative depth step (fraction of z) that counts as a self-occlusion edge."""

    def __post_init__(self):
        check_fields(self, crease_deg="angle", depth_jump_rel="positive")


def _neighbours(a: np.ndarray, fill) -> list[np.ndarray]:
    """The 4-neighbour images of ``a`` (H, W, ...) with ``fill`` outside the image."""
    out = []
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        b = np.full_like(a, fill)
        ys = slice(max(dy, 0), a.shape[0] + min(dy, 0))
        yd = slice(max(-dy, 0), a.shape[0] + min(-dy, 0))
        xs = slice(max(dx, 0), a.shape[1] + min(dx, 0))
        xd = slice(max(-dx, 0), a.shape[1] + min(-dx, 0))
        b[yd, xd] = a[ys, xs]
        out.append(b)
    return out


def edge_maps(depth: np.ndarray, normals: np.ndarray, instance: np.ndarray,
              params: EdgeParams = EdgeParams()) -> np.ndarray:
    """Edge pixels of every instance at once: (H, W) bool (an edge pixel belongs to ``instance``).

    Args:
        depth: (H, W) metric depth, 0 where nothing is seen.
        normals: (H, W, 3) unit camera-frame normals.
        instance: (H, W) int instance ids, 0 for background.
    """
    depth = np.asarray(depth, np.float32)
    inst = np.asarray(instance)
    if depth.shape != inst.shape or normals.shape != depth.shape + (3,):
        raise InputError(
            f"edge_maps needs depth (H, W), normals (H, W, 3), instance (H, W); got "
            f"{depth.shape}, {normals.shape}, {inst.shape}"
        )
    fg = inst > 0
    cos_crease = np.cos(np.radians(params.crease_deg))
    edge = np.zeros(depth.shape, dtype=bool)
    far = np.float32(np.inf)
    z_safe = np.where(fg, depth, far)
    for z_n, i_n, n_n in zip(_neighbours(z_safe, far), _neighbours(inst, 0),
                             _neighbours(normals, 0.0), strict=True):
        same = i_n == inst
        silhouette = ~same & (z_n > depth)  # neighbour is background or behind us
        jump = same & (z_n - depth > params.depth_jump_rel * depth)
        crease = same & (np.einsum("hwc,hwc->hw", n_n, normals) < cos_crease)
        edge |= silhouette | jump | crease
    edge &= fg
    return edge


def edge_map_reference(depth: np.ndarray, normals: np.ndarray, instance: np.ndarray,
                       params: EdgeParams = EdgeParams()) -> np.ndarray:
    """Slow per-pixel loop of the same definition as :func:`edge_maps`, kept to test it against."""
    H, W = depth.shape
    out = np.zeros((H, W), dtype=bool)
    cos_crease = np.cos(np.radians(params.crease_deg))
    for y in range(H):
        for x in range(W):
            i = instance[y, x]
            if i <= 0:
                continue
            z = depth[y, x]
            for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                yy, xx = y + dy, x + dx
                if not (0 <= yy < H and 0 <= xx < W) or instance[yy, xx] <= 0:
                    out[y, x] = True
                    break
                if instance[yy, xx] != i:
                    if depth[yy, xx] > z:
                        out[y, x] = True
                        break
                    continue
                if depth[yy, xx] - z > params.depth_jump_rel * z:
                    out[y, x] = True
                    break
                if float(np.dot(normals[yy, xx], normals[y, x])) < cos_crease:
                    out[y, x] = True
                    break
    return out


def _disk(radius: float) -> np.ndarray:
    r = int(np.floor(radius))
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    return x * x + y * y <= radius * radius + 1e-9


def outline_dense_edges(edge: np.ndarray, radius_px: float, threshold: float = 0.5,
                        lines: np.ndarray | None = None) -> np.ndarray:
    """``(H, W)`` bool edges of ``edge (H, W)`` (a probability or a 0/1 map) with every dense region replaced
    by its outline.

    A dense region is the union of the disks of radius ``radius_px`` that fit inside the pixels above
    ``threshold`` (a morphological opening): lines up to ``2 · radius_px`` px wide have none. Outside the
    dense regions the result is ``lines`` (e.g. the ridges of a probability map; default: ``edge >
    threshold``); inside, only the regions' border pixels. ``radius_px < 1`` returns ``lines`` unchanged.
    """
    from scipy import ndimage

    edge = np.asarray(edge)
    if edge.ndim != 2:
        raise InputError(f"outline_dense_edges: expected an (H, W) edge map, got shape {edge.shape}")
    on = edge > threshold
    lines = on if lines is None else np.asarray(lines) > 0
    if lines.shape != edge.shape:
        raise InputError(f"outline_dense_edges: lines {lines.shape} and edge {edge.shape} differ")
    if radius_px < 1 or not on.any():
        return lines.copy()
    disk = _disk(radius_px)
    # Only the window around the pixels above threshold (plus the disk's reach) can change: a part's
    # edges cover a few % of a full frame, which the training crops pass here one instance at a time.
    m = int(np.floor(radius_px)) + 1
    ys, xs = np.flatnonzero(on.any(1)), np.flatnonzero(on.any(0))
    win = (slice(max(ys[0] - m, 0), ys[-1] + m + 1), slice(max(xs[0] - m, 0), xs[-1] + m + 1))
    on_w = on[win]
    dense = ndimage.binary_dilation(ndimage.binary_erosion(on_w, disk), disk) & on_w
    out = lines.copy()
    if not dense.any():
        return out
    border = dense & ~ndimage.binary_erosion(dense, border_value=0)
    out[win] = (out[win] & ~dense) | border
    return out
